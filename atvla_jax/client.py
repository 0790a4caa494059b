"""A client for `python -m atvla_jax.serve`: what a robot loop imports to run the policy remotely.

    from atvla_jax.client import PolicyClient

    with PolicyClient("127.0.0.1", 8000) as policy:      # reads the server's metadata on connect
        policy.slow(images, "open the red drawer")       # [3, H, W, 3] in [0, 1] (or uint8) + text or token ids
        for t in range(horizon):
            out = policy.fast(state, tactile={"force6d": f})   # raw state [14]; touch in sensor units
            robot.execute(out["actions"][:4])            # [H, 14] absolute targets (env units)
            if t % 3 == 2:
                policy.slow(images, instruction)         # refresh the server's SlowCache
        # or, on the paper's slow:fast schedule (1:1 with the gate off, 3:1 with it on):
        out = policy.step(images, instruction, state, tactile={"force6d": f})

The wire format is websockets + msgpack, numpy arrays as maps {"__ndarray__": True, "data": bytes,
"dtype": str, "shape": [...]} (the convention openpi's client uses). Every request is a map with an
"endpoint" ("slow", "fast", "metadata", "echo"); every reply is a map, either the result or
{"error": {"kind": ..., "message": ...}}, which `PolicyClient` raises as `ServerError`. This module needs
only numpy, msgpack and websockets (`pip install 'atvla-jax[serve]'`), never JAX.
"""
from __future__ import annotations

import inspect

import numpy as np

try:
    import msgpack
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect as _connect
except ImportError as e:  # pragma: no cover - depends on the install
    raise ImportError(f"atvla_jax.client needs the serve extra: pip install 'atvla-jax[serve]' ({e})") from e

# Numeric kinds only: an object dtype would let a message build arbitrary Python objects.
WIRE_KINDS = "biuf"
MAX_MESSAGE_BYTES = 64 * 2**20


# websockets >= 17 asks `connect` callers for `legacy=True` to get a plain connection back (no warning); the
# threading client has keepalive pings (on by default) only in newer releases.
_PARAMS = inspect.signature(_connect).parameters
_OPTIONS = {**({"legacy": True} if "legacy" in _PARAMS else {}), **({"ping_interval": None} if "ping_interval" in _PARAMS
                                                                    else {})}


class WireError(ValueError):
    """A message that does not decode: not msgpack, or an array whose bytes do not match its shape."""


class ServerError(RuntimeError):
    """The server answered a request with an error; `kind` is "bad_request", "no_cache" or "internal"."""

    def __init__(self, kind: str, message: str):
        super().__init__(f"[{kind}] {message}")
        self.kind, self.message = kind, message


def _encode(obj):
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in WIRE_KINDS:
            raise TypeError(f"cannot send an array of dtype {obj.dtype} (numeric dtypes only)")
        return {"__ndarray__": True, "data": np.ascontiguousarray(obj).tobytes(), "dtype": obj.dtype.str,
                "shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot send an object of type {type(obj).__name__}")


def _decode(obj: dict):
    if obj.get("__ndarray__") is not True:
        return obj
    try:
        dtype = np.dtype(obj["dtype"])
        shape = tuple(int(s) for s in obj["shape"])
        data = obj["data"]
    except (KeyError, TypeError, ValueError) as e:
        raise WireError(f"malformed array in message: {e}") from e
    if dtype.kind not in WIRE_KINDS:
        raise WireError(f"array dtype {dtype} is not allowed (numeric dtypes only)")
    if any(s < 0 for s in shape) or len(data) != int(np.prod(shape, dtype=np.int64)) * dtype.itemsize:
        raise WireError(f"array of shape {list(shape)} and dtype {dtype} needs "
                        f"{int(np.prod(shape, dtype=np.int64)) * dtype.itemsize} bytes, got {len(data)}")
    return np.frombuffer(data, dtype).reshape(shape)


def pack(obj) -> bytes:
    """msgpack bytes of a tree of dicts, lists, scalars, strings and numpy arrays."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpack(data: bytes):
    """The tree `pack` encoded (arrays come back as read-only numpy arrays); `WireError` if it does not decode."""
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=False)
    except WireError:
        raise
    except Exception as e:  # msgpack raises several unrelated types on garbage
        raise WireError(f"not a msgpack message: {type(e).__name__}: {e}") from e


class PolicyClient:
    """A blocking connection to a policy server; one SlowCache per connection lives on the server.

    `timeout` (s) bounds every wait for a reply (the first slow call at a new batch size compiles on the
    server: allow for it). Use as a context manager or call `close()`.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8000, *, timeout: float = 60.0):
        self.timeout = timeout
        # No keepalive pings: a server computing on its event loop (a first call at a new batch size compiles)
        # cannot answer them; `timeout` bounds every wait instead.
        self._ws = _connect(f"ws://{host}:{port}", compression=None, max_size=MAX_MESSAGE_BYTES,
                            open_timeout=timeout, close_timeout=5.0, **_OPTIONS)
        self.metadata = self._receive()
        self._since_slow, self._gate_on = None, False  # the schedule of `step`

    def _receive(self):
        try:
            reply = unpack(self._ws.recv(timeout=self.timeout))
        except TimeoutError as e:
            raise TimeoutError(f"no reply from the policy server within {self.timeout} s") from e
        except ConnectionClosed as e:
            raise ConnectionError(f"the policy server closed the connection ({e})") from e
        if isinstance(reply, dict) and "error" in reply:
            err = reply["error"]
            raise ServerError(str(err.get("kind", "unknown")), str(err.get("message", "")))
        return reply

    def request(self, endpoint: str, **fields) -> dict:
        """Send one request and wait for its reply (raises `ServerError` on an error reply)."""
        try:
            self._ws.send(pack({"endpoint": endpoint, **fields}))
        except ConnectionClosed as e:
            raise ConnectionError(f"the policy server closed the connection ({e})") from e
        return self._receive()

    def slow(self, images, instruction) -> dict:
        """Run the slow stream on the server and keep its SlowCache there.

        `images`: [3, H, W, 3] (or [B, 3, H, W, 3]) float in [0, 1] or uint8; `instruction`: a string (the
        server's tokenizer encodes it), token ids [L] / [B, L], or a list of B strings.
        Returns {"batch": B, "tokens": [T] mask of the cache, "seconds": server compute time}."""
        if not isinstance(instruction, (str, list)):
            instruction = np.asarray(instruction)
        return self.request("slow", images=np.asarray(images), instruction=instruction)

    def fast(self, state, tactile: dict | None = None, *, privileged=None, seed: int | None = None) -> dict:
        """One fast-stream call on the last SlowCache of this connection.

        `state`: [14] (or [B, 14]) in the units the server expects (metadata["units"]); `tactile`: {format:
        array} (the server reads metadata["tactile_format"]; a vanilla model needs none). Returns
        {"actions": [H, 14] (or [B, H, 14]), "gate_prob": float (or [B]), "seconds": server compute time}."""
        fields = {"state": np.asarray(state)}
        if tactile is not None:
            fields["tactile"] = {k: np.asarray(v) for k, v in tactile.items()}
        if privileged is not None:
            fields["privileged"] = np.asarray(privileged)
        if seed is not None:
            fields["seed"] = int(seed)
        return self.request("fast", **fields)

    def step(self, images, instruction, state, tactile: dict | None = None, **fast_options) -> dict:
        """One control tick on the paper's schedule (as `train.evaluate` runs it): the slow stream is refreshed
        when the gate was inactive at the previous tick (1:1) or the cache has served
        metadata["slow_ratio_when_gate_active"] fast calls (3:1 for dual-stream variants); then one fast call.
        The reply of `fast`, plus "slow_refreshed"."""
        ratio = int(self.metadata.get("slow_ratio_when_gate_active", 1))
        refresh = self._since_slow is None or not self._gate_on or self._since_slow >= ratio
        if refresh:
            self.slow(images, instruction)
            self._since_slow = 0
        out = self.fast(state, tactile, **fast_options)
        self._since_slow += 1
        self._gate_on = bool(np.all(out["gate_active"]))
        return {**out, "slow_refreshed": refresh}

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
