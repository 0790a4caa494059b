"""Serve a policy over websockets: a slow endpoint fills a SlowCache on the server, a fast endpoint reads it.

    runtime = serve.Runtime(params, cfg)                 # the model's own units; train.serve.load(DIR): a checkpoint's
    with serve.PolicyServer(runtime, port=0) as server:  # then `atvla_jax.client.PolicyClient("127.0.0.1", server.port)`
        ...

The command line (a checkpoint from disk, in robot units) is `python -m train.serve`: reading a checkpoint is
train's, and this module needs nothing but the model.

Protocol (`atvla_jax.client` is the client): on connect the server sends its metadata (config, variant,
tactile format, shapes, units, the slow:fast schedule); then each request is one msgpack map with an
"endpoint" and gets one reply:
- "slow": images [3, H, W, 3] (or [B, ...]) float in [0, 1] or uint8, instruction (text, token ids [L] /
  [B, L], or B texts) -> the connection's SlowCache is replaced; reply {"batch", "tokens", "seconds"}.
- "fast": state [14] (or [B, 14]), tactile {format: array}, optional seed -> {"actions" [H, 14] (or
  [B, H, 14]), "gate_prob", "gate_active", "seconds"}, on the connection's last SlowCache.
- "metadata"; "echo" (the request back: the transport alone, for the bench).
Errors come back as {"error": {"kind", "message"}}: "bad_request" (not msgpack, missing field, wrong shape or
dtype, unknown endpoint, non-finite values, batch != the cache's), "no_cache" (a fast call before any slow
call) and "internal"; the connection stays open and the server keeps serving.

Units: a checkpoint served from disk (`train.serve.load`) takes the raw robot state (normalized on the server with
the checkpoint's stats) and returns absolute env targets (`train.action_space.decode`), as the closed-loop eval
does; a `Runtime` built from bare params speaks the model's normalized units. Both programs are jitted and
warmed up at batch 1 at start-up; another batch size compiles on its first call.

The socket IO runs on an asyncio loop in a background thread and, by default, each request is computed on that
loop (batch-1 latency first: on this 2-core host every thread hand-off costs ~0.1-0.5 ms); with
`compute_thread=True` (`--compute-thread`) requests run on one worker thread instead, so a long compile (a new
batch size) never stalls pings or `stop()`. `stop()` (or SIGINT / SIGTERM under the CLI, or `max_seconds`)
closes every connection and returns once the port is free. `compute`: the `config.Compute` both programs run
with (default f32, jnp ops).
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import logging
import os
import platform
import threading
import time
from typing import Callable, NamedTuple

import jax
import numpy as np

from atvla_jax import observations, policy
from atvla_jax.client import MAX_MESSAGE_BYTES, WireError, pack, unpack
from atvla_jax.config import COMPUTE, Compute, Config

log = logging.getLogger("atvla_jax.serve")


class RequestError(ValueError):
    """A request the server cannot serve; `kind` goes back to the client with the message."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


class Units(NamedTuple):
    """How the robot's units map to the model's (traceable: both run inside the jitted fast program)."""

    name: str  # "env": raw state in, absolute targets out; "normalized": the model's own units
    prepare: Callable[[dict], dict]  # fast inputs in robot units -> the model's
    decode: Callable[[jax.Array, jax.Array], jax.Array]  # (chunk [B, H, 14], raw state [B, 14]) -> robot units


NORMALIZED = Units("normalized", lambda inputs: inputs, lambda actions, state: actions)


@dataclasses.dataclass
class Session:
    """One connection's state: its SlowCache and how many fast calls it has served."""

    cache: policy.SlowCache | None = None
    batch: int = 0
    fast_calls: int = 0
    seed: int = 0


def _as_float(x, field: str, batched_ndim: int) -> tuple[np.ndarray, bool]:
    """`x` as float32 with a batch axis (added when `x` has `batched_ndim - 1` dims); (array, was_batched)."""
    if not isinstance(x, np.ndarray):
        try:
            x = np.asarray(x, np.float32)
        except (TypeError, ValueError) as e:
            raise RequestError("bad_request", f"{field}: expected a numeric array, got {type(x).__name__}") from e
    if x.dtype.kind not in "fiu":
        raise RequestError("bad_request", f"{field}: expected a float array, got dtype {x.dtype}")
    if x.ndim not in (batched_ndim, batched_ndim - 1):
        raise RequestError("bad_request", f"{field}: expected {batched_ndim - 1} dims (one sample) or {batched_ndim} "
                                          f"(a batch), got shape {list(x.shape)}")
    batched = x.ndim == batched_ndim
    x = x.astype(np.float32, copy=False)
    x = x if batched else x[None]
    if not np.isfinite(x).all():
        raise RequestError("bad_request", f"{field}: holds NaN or inf")
    return x, batched


class Runtime:
    """The policy as the server runs it: the two jitted programs (warmed up), request checks, sessions.

    `params`, `cfg`: the model; `units`: see `Units` (default: the model's normalized units); `tokenize`:
    text -> token ids [L] (None: the slow endpoint takes token ids only); `info`: extra metadata; `slow_ratio`:
    the fast calls per slow call the metadata advises while the gate is active, for dual-stream variants
    (`train.serve.load` passes the closed-loop eval's, `train.evaluate.EvalConfig.slow_ratio`); `compute`: how both
    programs run.
    """

    def __init__(self, params: dict, cfg: Config, *, units: Units = NORMALIZED,
                 tokenize: Callable[[str], np.ndarray] | None = None, info: dict | None = None, warmup: bool = True,
                 slow_ratio: int = 3, compute: Compute = COMPUTE):
        self.params, self.cfg, self.units, self.tokenize, self.compute = params, cfg, units, tokenize, compute
        self.info = dict(info or {})
        self._slow_ratio = slow_ratio

        def fast_program(params, cache, inputs, seed, count):
            key = jax.random.fold_in(jax.random.PRNGKey(seed), count)
            raw_state = inputs["state"]
            actions, gate_prob = policy.fast_stream(params, cache, units.prepare(inputs), key, cfg, compute=compute)
            return units.decode(actions, raw_state), gate_prob

        self._fast = jax.jit(fast_program)
        self.compile_seconds = self.warmup() if warmup else None

    # ---- metadata -------------------------------------------------------------------------------
    @property
    def slow_ratio(self) -> int:
        """Fast calls per slow call while the gate is active (3:1 for dual-stream variants; 1:1 otherwise)."""
        return self._slow_ratio if (self.cfg.dual_stream and self.cfg.uses_gate) else 1

    @property
    def metadata(self) -> dict:
        c = self.cfg
        return {"server": "atvla_jax.serve", "protocol": 1, "config": c.name, "variant": c.variant,
                "tactile_format": c.tactile_format if c.uses_touch else None, "uses_gate": c.uses_gate,
                "gate_threshold": c.gate_threshold, "image_shape": [c.n_cameras, c.image_size, c.image_size, 3],
                "state_dim": c.state_dim, "tactile_shape": list(c.tactile_shape()) if c.uses_touch else None,
                "privileged_dim": c.privileged_dim, "chunk": c.chunk, "action_dim": c.action_dim,
                "max_text_tokens": c.max_text_tokens, "text_instructions": self.tokenize is not None,
                "units": self.units.name, "slow_ratio_when_gate_active": self.slow_ratio,
                "compile_seconds": self.compile_seconds, **self.info}

    # ---- the two endpoints ---------------------------------------------------------------------
    def slow(self, session: Session, request: dict) -> dict:
        t0 = time.perf_counter()
        obs = self.slow_inputs(request)
        cache = jax.block_until_ready(policy.slow_stream(self.params, obs, self.cfg, compute=self.compute))  # "ready"
        mask = np.asarray(cache.mask)
        session.cache, session.batch = cache, obs["images"].shape[0]
        return {"batch": session.batch, "tokens": mask[0] if session.batch == 1 else mask,
                "seconds": time.perf_counter() - t0}

    def fast(self, session: Session, request: dict) -> dict:
        t0 = time.perf_counter()
        if session.cache is None:
            raise RequestError("no_cache", "fast call before any slow call on this connection: send a 'slow' "
                                           "request (images + instruction) first")
        inputs, batched = self.fast_inputs(request, session.batch)
        seed = request.get("seed", session.seed)
        if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2**32:
            raise RequestError("bad_request", f"seed: expected an integer in [0, 2**32), got {seed!r}")
        actions, gate_prob = self._fast(self.params, session.cache, inputs, np.uint32(seed),
                                        np.uint32(session.fast_calls % 2**32))
        actions, gate_prob = np.asarray(actions), np.asarray(gate_prob)
        session.fast_calls += 1
        active = gate_prob > self.cfg.gate_threshold if self.cfg.uses_gate else np.zeros_like(gate_prob, bool)
        if not batched:
            return {"actions": actions[0], "gate_prob": float(gate_prob[0]), "gate_active": bool(active[0]),
                    "seconds": time.perf_counter() - t0}
        return {"actions": actions, "gate_prob": gate_prob, "gate_active": active, "seconds": time.perf_counter() - t0}

    def handle(self, session: Session, request) -> dict:
        """One decoded request -> its reply (errors as {"error": ...}; never raises for a bad request)."""
        try:
            if not isinstance(request, dict):
                raise RequestError("bad_request", f"a request must be a map, got {type(request).__name__}")
            endpoint = request.get("endpoint")
            if endpoint == "fast":
                return self.fast(session, request)
            if endpoint == "slow":
                return self.slow(session, request)
            if endpoint == "metadata":
                return self.metadata
            if endpoint == "echo":
                return request
            raise RequestError("bad_request", f"endpoint {endpoint!r}: expected 'slow', 'fast', 'metadata' or 'echo'")
        except RequestError as e:
            return {"error": {"kind": e.kind, "message": str(e)}}
        except observations.ObservationError as e:
            return {"error": {"kind": "bad_request", "message": str(e)}}
        except Exception as e:  # a bug of ours: say so, keep serving
            log.exception("request failed")
            return {"error": {"kind": "internal", "message": f"{type(e).__name__}: {e}"}}

    # ---- request -> model inputs (numpy, before anything reaches JAX) ---------------------------
    def slow_inputs(self, request: dict) -> dict:
        for name in ("images", "instruction"):
            if name not in request:
                raise RequestError("bad_request", f"missing field {name!r} of a slow request")
        images = request["images"]
        if isinstance(images, np.ndarray) and images.dtype == np.uint8:
            images = images.astype(np.float32) / 255.0
        images, batched = _as_float(images, "images", 5)
        instruction = self._tokens(request["instruction"], images.shape[0] if batched else None)
        obs = {"images": images, "instruction": instruction}
        observations.check_slow(obs, self.cfg, where="request")
        return obs

    def _tokens(self, instruction, batch: int | None) -> np.ndarray:
        texts = [instruction] if isinstance(instruction, str) else instruction
        if isinstance(texts, list) and texts and all(isinstance(t, str) for t in texts):
            if self.tokenize is None:
                raise RequestError("bad_request", "this server has no tokenizer: send the instruction as token ids")
            return np.stack([np.asarray(self.tokenize(t), np.int32) for t in texts])
        ids = np.asarray(instruction) if not isinstance(instruction, np.ndarray) else instruction
        if ids.dtype.kind not in "iu":
            raise RequestError("bad_request", f"instruction: expected text or integer token ids, got dtype {ids.dtype}")
        ids = ids[None] if ids.ndim == 1 and batch is None else ids
        if ids.size and (ids.min() < 0 or ids.max() >= self.cfg.vocab_size):
            raise RequestError("bad_request", f"instruction: token ids must lie in [0, {self.cfg.vocab_size}), got "
                                              f"[{ids.min()}, {ids.max()}]")
        return ids.astype(np.int32, copy=False)

    def fast_inputs(self, request: dict, cache_batch: int) -> tuple[dict, bool]:
        cfg = self.cfg
        if "state" not in request:
            raise RequestError("bad_request", "missing field 'state' of a fast request")
        state, batched = _as_float(request["state"], "state", 2)
        inputs = {"state": state}
        if cfg.privileged_dim:
            if "privileged" not in request:
                raise RequestError("bad_request", "missing field 'privileged' (this model reads it)")
            inputs["privileged"], _ = _as_float(request["privileged"], "privileged", 2)
        if cfg.uses_touch:
            fmt = cfg.tactile_format
            tactile = request.get("tactile")
            if not isinstance(tactile, dict) or fmt not in tactile:
                raise RequestError("bad_request", f"missing field tactile[{fmt!r}] (this model reads {fmt} touch)")
            inputs["tactile"] = {fmt: _as_float(tactile[fmt], f"tactile[{fmt!r}]", 1 + len(cfg.tactile_shape()))[0]}
        observations.check_fast(inputs, cfg, where="request")
        if state.shape[0] != cache_batch:
            raise RequestError("bad_request", f"state: batch {state.shape[0]} != batch {cache_batch} of the last "
                                              "slow call (send a slow request at this batch size first)")
        return inputs, batched

    # ---- start-up --------------------------------------------------------------------------------
    def warmup(self) -> dict:
        """Compile and run both programs once at batch 1; returns their first-call seconds."""
        c = self.cfg
        session, out = Session(), {}
        t0 = time.perf_counter()
        self.slow(session, {"images": np.zeros((1, c.n_cameras, c.image_size, c.image_size, 3), np.float32),
                            "instruction": np.ones((1, c.max_text_tokens), np.int32)})
        out["slow"] = time.perf_counter() - t0
        request = {"state": np.zeros((1, c.state_dim), np.float32)}
        if c.privileged_dim:
            request["privileged"] = np.zeros((1, c.privileged_dim), np.float32)
        if c.uses_touch:
            request["tactile"] = {c.tactile_format: np.zeros((1, *c.tactile_shape()), np.float32)}
        t0 = time.perf_counter()
        self.fast(session, request)
        out["fast"] = time.perf_counter() - t0
        return out


class PolicyServer:
    """A websocket server of a `Runtime`; one `Session` (one SlowCache) per connection.

        with PolicyServer(runtime, port=0) as server:   # start() on enter, stop() on exit
            client = PolicyClient("127.0.0.1", server.port)

    `max_seconds`: stop by itself after that long (a bound for benches and tests; None = serve until stopped).
    `compute_thread`: run requests on a worker thread instead of the event loop (see the module doc).
    """

    def __init__(self, runtime: Runtime, host: str = "127.0.0.1", port: int = 8000, *,
                 max_seconds: float | None = None, max_message_bytes: int = MAX_MESSAGE_BYTES,
                 compute_thread: bool = False):
        self.runtime, self.host, self.port = runtime, host, port
        self.max_seconds, self.max_message_bytes = max_seconds, max_message_bytes
        self.compute_thread = compute_thread
        self.requests = 0
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._stopped = threading.Event()
        self._error: BaseException | None = None
        # One compute thread (when asked for): requests of all connections run in order, the event loop stays free.
        self._compute = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="atvla-serve-compute")

    def start(self) -> "PolicyServer":
        """Listen (in a background thread) and return once the port is bound; `self.port` is the real port."""
        if self._thread is not None:
            raise RuntimeError("server already started")
        self._thread = threading.Thread(target=self._run, name="atvla-serve-io", daemon=True)
        self._thread.start()
        self._ready.wait()
        if self._error is not None:
            self._compute.shutdown(wait=False)
            raise self._error
        return self

    def request_stop(self) -> None:
        """Ask the server to stop and return at once (safe from a signal handler or another thread)."""
        if self._loop is not None and not self._stopped.is_set():
            try:
                self._loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:  # the loop has just closed
                pass

    def stop(self, timeout: float = 10.0) -> None:
        """Close the listening socket and every connection; returns when the server thread has ended."""
        if self._thread is None:
            return
        self.request_stop()
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise RuntimeError(f"the server did not stop within {timeout} s")
        self._compute.shutdown(wait=True)

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the server has stopped (True) or `timeout` passed (False)."""
        return self._stopped.wait(timeout)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive() and not self._stopped.is_set()

    def __enter__(self) -> "PolicyServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---- the event loop ---------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as e:  # reported by start() when it happens before the port is bound
            self._error = e
            log.exception("server failed")
        finally:
            self._stopped.set()
            self._ready.set()

    async def _main(self) -> None:
        from websockets.asyncio.server import serve

        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        async with serve(self._connection, self.host, self.port, compression=None,
                         max_size=self.max_message_bytes) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            try:
                await asyncio.wait_for(self._stop.wait(), self.max_seconds)
            except asyncio.TimeoutError:
                log.info("max_seconds=%s reached: stopping", self.max_seconds)
            server.close()  # closes the connections too (1001, going away)
            await server.wait_closed()

    async def _connection(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        session, loop = Session(), asyncio.get_running_loop()
        try:
            await ws.send(pack(self.runtime.metadata))
            async for message in ws:  # ends when the client or stop() closes the connection
                if self.compute_thread:
                    reply = await loop.run_in_executor(self._compute, self._reply, session, message)
                else:
                    reply = self._reply(session, message)
                await ws.send(reply)
        except ConnectionClosed:
            pass

    def _reply(self, session: Session, message) -> bytes:
        self.requests += 1
        if isinstance(message, str):
            reply = {"error": {"kind": "bad_request", "message": "send binary msgpack frames, not text"}}
        else:
            try:
                reply = self.runtime.handle(session, unpack(message))
            except WireError as e:
                reply = {"error": {"kind": "bad_request", "message": str(e)}}
        try:
            return pack(reply)
        except Exception as e:  # e.g. an echo of something msgpack cannot encode
            return pack({"error": {"kind": "internal", "message": f"reply does not encode: {e}"}})


# ---- the bench ---------------------------------------------------------------------------------------

def _stats(times) -> dict:
    ms = np.asarray(times) * 1e3
    return {"p50_ms": float(np.percentile(ms, 50)), "p90_ms": float(np.percentile(ms, 90)),
            "p99_ms": float(np.percentile(ms, 99)), "mean_ms": float(ms.mean()), "min_ms": float(ms.min()),
            "n": int(ms.size)}


def bench(runtime: Runtime, iters: int = 300, warmup: int = 20, compute_thread: bool = False) -> dict:
    """Batch-1 latency of the fast endpoint in process and over the wire (localhost), interleaved call by
    call so both see the same machine load; plus the slow endpoint and a bare echo of a fast request."""
    from atvla_jax.client import PolicyClient

    c = runtime.cfg
    rng = np.random.default_rng(0)
    images = rng.random((c.n_cameras, c.image_size, c.image_size, 3), np.float32)
    tokens = rng.integers(3, c.vocab_size, c.max_text_tokens).astype(np.int32)
    state = rng.standard_normal(c.state_dim).astype(np.float32)
    tactile = {c.tactile_format: rng.random(c.tactile_shape(), np.float32)} if c.uses_touch else None
    fast_request = {"endpoint": "fast", "state": state, **({"tactile": tactile} if tactile else {})}
    slow_request = {"endpoint": "slow", "images": images, "instruction": tokens}
    local = Session()
    load_before = os.getloadavg()[0]
    times = {k: [] for k in ("fast_in_process", "fast_remote", "echo_remote", "slow_in_process", "slow_remote")}
    with PolicyServer(runtime, port=0, max_seconds=600, compute_thread=compute_thread) as server, \
            PolicyClient("127.0.0.1", server.port) as client:
        runtime.handle(local, slow_request)
        client.slow(images, tokens)
        for i in range(warmup + iters):
            t = [time.perf_counter()]
            r = runtime.handle(local, fast_request)
            t.append(time.perf_counter())
            client.fast(state, tactile)
            t.append(time.perf_counter())
            client.request("echo", state=state, **({"tactile": tactile} if tactile else {}))
            t.append(time.perf_counter())
            assert "error" not in r, r
            if i >= warmup:
                for k, a, b in (("fast_in_process", 0, 1), ("fast_remote", 1, 2), ("echo_remote", 2, 3)):
                    times[k].append(t[b] - t[a])
        for i in range(max(10, iters // 10)):
            t0 = time.perf_counter()
            runtime.handle(local, slow_request)
            t1 = time.perf_counter()
            client.slow(images, tokens)
            times["slow_in_process"].append(t1 - t0)
            times["slow_remote"].append(time.perf_counter() - t1)
    figures = {k: _stats(v) for k, v in times.items()}
    per_call = np.asarray(times["fast_remote"]) - np.asarray(times["fast_in_process"])
    overhead = {"p50_ms": float(np.percentile(per_call * 1e3, 50)),
                "p50_difference_ms": figures["fast_remote"]["p50_ms"] - figures["fast_in_process"]["p50_ms"],
                "echo_p50_ms": figures["echo_remote"]["p50_ms"], "target_ms": 1.0}
    return {"latency": figures, "transport_overhead_fast": overhead,
            "request_bytes": {"fast": len(pack(fast_request)), "slow": len(pack(slow_request))},
            "reply_bytes_fast": len(pack(runtime.handle(local, fast_request))),
            "model": {"config": c.name, "variant": c.variant, **{k: runtime.info[k] for k in ("checkpoint", "step")
                                                                  if k in runtime.info}},
            "compile_seconds": runtime.compile_seconds,
            "machine": {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
                        "jax": jax.__version__, "backend": jax.default_backend(),
                        "load_average_1m": [round(load_before, 2), round(os.getloadavg()[0], 2)]},  # before, after
            "iters": iters, "batch": 1, "compute_thread": compute_thread}


def print_bench(result: dict) -> None:
    """The bench's figures as a table."""
    print(f"{'batch-1 latency (ms)':28s} {'p50':>8s} {'p90':>8s} {'p99':>8s} {'min':>8s}")
    for name, f in result["latency"].items():
        print(f"{name:28s} {f['p50_ms']:8.3f} {f['p90_ms']:8.3f} {f['p99_ms']:8.3f} {f['min_ms']:8.3f}")
    o = result["transport_overhead_fast"]
    print(f"transport overhead per fast call: p50 {o['p50_ms']:.3f} ms (paired), difference of p50s "
          f"{o['p50_difference_ms']:.3f} ms, bare echo p50 {o['echo_p50_ms']:.3f} ms (target <= {o['target_ms']} ms)")


if __name__ == "__main__":  # the command line reads checkpoints, which is train's: it moved there, same flags
    raise SystemExit("the server's command line is `python -m train.serve` (same flags); atvla_jax.serve is the "
                     "library it runs")
