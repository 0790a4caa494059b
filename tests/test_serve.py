"""The policy server: served actions are the in-process streams' actions, bad requests get error replies
(never a dead server), and the server stops cleanly (stop(), max_seconds, SIGTERM)."""
import dataclasses
import json
import os
import pathlib
import re
import signal
import socket
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

pytest.importorskip("websockets")
pytest.importorskip("msgpack")

from atvla_jax import config, policy, serve  # noqa: E402
from atvla_jax.client import PolicyClient, ServerError, WireError, pack, unpack  # noqa: E402
from train.main import SHIPPED  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
TINY = config.get("sim_small", variant="Ex3", slow_layers=1, expert_layers=2, chunk=8, adaln_zero=False)


@pytest.fixture(scope="module")
def runtime():
    return serve.Runtime(policy.init(jax.random.key(0), TINY), TINY)


@pytest.fixture(params=[False, True], ids=["on_the_loop", "compute_thread"])
def server(runtime, request):
    with serve.PolicyServer(runtime, port=0, max_seconds=120, compute_thread=request.param) as s:
        yield s


def observation(rng, cfg=TINY):
    return {"images": rng.random((cfg.n_cameras, cfg.image_size, cfg.image_size, 3), np.float32),
            "instruction": rng.integers(3, 300, cfg.max_text_tokens).astype(np.int32),
            "state": rng.standard_normal(cfg.state_dim).astype(np.float32),
            "tactile": {"force6d": (rng.standard_normal(cfg.tactile_shape("force6d")) * 2).astype(np.float32)}}


def test_wire_format_round_trips_arrays_and_refuses_what_is_not_numeric():
    tree = {"a": np.arange(6, dtype=np.int32).reshape(2, 3), "b": [np.float32(1.5), "text", None],
            "c": {"d": np.ones((2, 0, 3), np.float16), "e": np.array([True, False])}}
    back = unpack(pack(tree))
    assert back["a"].dtype == np.int32 and (back["a"] == tree["a"]).all()
    assert back["b"] == [1.5, "text", None] and back["c"]["d"].shape == (2, 0, 3)
    assert back["c"]["e"].tolist() == [True, False]
    with pytest.raises(TypeError, match="dtype object"):
        pack({"x": np.array([object()])})
    bad = pack({"__ndarray__": True, "data": b"\x00" * 5, "dtype": "<f4", "shape": [2]})
    with pytest.raises(WireError, match="needs 8 bytes, got 5"):
        unpack(bad)
    with pytest.raises(WireError, match="not allowed"):
        unpack(pack({"__ndarray__": True, "data": b"", "dtype": "|O", "shape": [0]}))
    with pytest.raises(WireError, match="not a msgpack message"):
        unpack(b"\xc1\xc1")


def test_served_actions_are_the_in_process_streams_actions(server, runtime):
    rng = np.random.default_rng(0)
    obs = observation(rng)
    with PolicyClient("127.0.0.1", server.port, timeout=60) as client:
        meta = client.metadata
        assert (meta["variant"], meta["tactile_format"], meta["chunk"], meta["units"]) == ("Ex3", "force6d", 8,
                                                                                           "normalized")
        assert meta["slow_ratio_when_gate_active"] == 3 and set(meta["compile_seconds"]) == {"slow", "fast"}
        slow = client.slow(obs["images"], obs["instruction"])
        assert slow["batch"] == 1 and slow["tokens"].shape == (TINY.n_image_tokens + TINY.max_text_tokens,)
        outs = [client.fast(obs["state"], obs["tactile"], seed=5) for _ in range(2)]
    batched = jax.tree.map(lambda x: x[None], obs)
    cache = policy.slow_stream(runtime.params, batched, TINY)
    for i, out in enumerate(outs):  # the server's key of the i-th fast call on a connection
        want, prob = policy.fast_stream(runtime.params, cache, batched, jax.random.fold_in(jax.random.PRNGKey(5), i),
                                        TINY)
        assert out["actions"].shape == (TINY.chunk, 14)
        np.testing.assert_allclose(out["actions"], np.asarray(want[0]), atol=1e-5)
        assert abs(out["gate_prob"] - float(prob[0])) < 1e-6 and out["gate_active"] == (out["gate_prob"] > 0.5)
    assert not np.allclose(outs[0]["actions"], outs[1]["actions"])  # fresh noise per call


def test_bad_requests_get_error_replies_and_the_server_keeps_serving(server):
    rng = np.random.default_rng(1)
    obs = observation(rng)
    with PolicyClient("127.0.0.1", server.port) as client:
        def error(endpoint, kind, pattern, **fields):
            with pytest.raises(ServerError, match=pattern) as e:
                client.request(endpoint, **fields)
            assert e.value.kind == kind, e.value

        error("fast", "no_cache", "before any slow call", state=obs["state"], tactile=obs["tactile"])
        error("slow", "bad_request", "missing field 'instruction'", images=obs["images"])
        error("slow", "bad_request", r"request\['images'\]: expected shape \[B, 3, 32, 32, 3\], got \[1, 3, 16, 16, 3\]",
              images=obs["images"][:, :16, :16], instruction=obs["instruction"])
        error("slow", "bad_request", "expected text or integer token ids", images=obs["images"],
              instruction=obs["instruction"].astype(np.float32))
        error("slow", "bad_request", "no tokenizer", images=obs["images"], instruction="open the red drawer")
        error("slow", "bad_request", r"token ids must lie in \[0, 512\)", images=obs["images"],
              instruction=obs["instruction"] + 600)
        error("teleport", "bad_request", "endpoint 'teleport'")
        client.slow(obs["images"], obs["instruction"])
        error("fast", "bad_request", "missing field 'state'", tactile=obs["tactile"])
        error("fast", "bad_request", r"missing field tactile\['force6d'\]", state=obs["state"])
        error("fast", "bad_request", r"request\['tactile'\]\['force6d'\]: expected shape \[B, 4, 6\], got \[1, 4, 5\]",
              state=obs["state"], tactile={"force6d": obs["tactile"]["force6d"][:, :5]})
        error("fast", "bad_request", "state: holds NaN", state=np.full(14, np.nan, np.float32), tactile=obs["tactile"])
        error("fast", "bad_request", "batch 2 != batch 1 of the last slow call", state=np.zeros((2, 14), np.float32),
              tactile={"force6d": np.zeros((2, 4, 6), np.float32)})
        error("fast", "bad_request", "expected 1 dims", state=np.zeros((1, 1, 14), np.float32), tactile=obs["tactile"])
        client._ws.send(b"\xc1 not msgpack")
        with pytest.raises(ServerError, match="not a msgpack message"):
            client._receive()
        client._ws.send("a text frame")
        with pytest.raises(ServerError, match="binary msgpack frames"):
            client._receive()
        out = client.fast(obs["state"], obs["tactile"])  # the same connection still works
        assert np.isfinite(out["actions"]).all()
        assert client.request("echo", x=np.arange(3))["x"].tolist() == [0, 1, 2]
    assert server.running


def test_each_connection_has_its_own_cache_and_a_batch_compiles_on_demand(server):
    rng = np.random.default_rng(2)
    obs = observation(rng)
    with PolicyClient("127.0.0.1", server.port) as a, PolicyClient("127.0.0.1", server.port) as b:
        a.slow(obs["images"], obs["instruction"])
        with pytest.raises(ServerError, match="before any slow call"):
            b.fast(obs["state"], obs["tactile"])
        b.slow(np.stack([obs["images"]] * 2), np.stack([obs["instruction"]] * 2))  # batch 2
        out = b.fast(np.stack([obs["state"]] * 2), {"force6d": np.stack([obs["tactile"]["force6d"]] * 2)})
        assert out["actions"].shape == (2, TINY.chunk, 14) and out["gate_prob"].shape == (2,)
        assert a.fast(obs["state"], obs["tactile"])["actions"].shape == (TINY.chunk, 14)


def test_step_runs_the_slow_stream_on_the_papers_schedule(server):
    rng = np.random.default_rng(4)
    obs = observation(rng)
    with PolicyClient("127.0.0.1", server.port) as client:
        refreshed = []
        for on in (False, False, True, True, True, True, True, False):
            out = client.step(obs["images"], obs["instruction"], obs["state"], obs["tactile"])
            refreshed.append(out["slow_refreshed"])
            client._gate_on = on  # as if the gate had said so: the schedule reads the previous tick's gate
    # tick 0: no cache; ticks 1, 2: the gate was off -> refresh; from tick 3 on the gate is on: 3:1
    assert refreshed == [True, True, True, False, False, True, False, False]


def test_stop_closes_connections_and_frees_the_port(runtime):
    s = serve.PolicyServer(runtime, port=0).start()
    client = PolicyClient("127.0.0.1", s.port)
    t0 = time.perf_counter()
    s.stop()
    assert time.perf_counter() - t0 < 5 and not s.running
    with pytest.raises(ConnectionError):
        client.request("echo")
    client.close()
    with socket.socket() as sock:  # the port is free again
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", s.port))
    s.stop()  # a second stop is a no-op
    bounded = serve.PolicyServer(runtime, port=0, max_seconds=0.3).start()
    assert bounded.wait(10), "max_seconds did not stop the server"
    bounded.stop()


def test_the_bench_reports_the_transport_overhead(runtime):
    result = serve.bench(runtime, iters=10, warmup=2)
    o = result["transport_overhead_fast"]
    assert {"p50_ms", "p50_difference_ms", "echo_p50_ms"} <= set(o) and result["latency"]["fast_remote"]["n"] == 10
    assert result["request_bytes"]["fast"] < 1000


def test_cli_serves_the_shipped_checkpoint_in_robot_units_and_stops_on_sigterm():
    proc = subprocess.Popen([sys.executable, "-m", "train.serve", "--checkpoint", "checkpoints/vanilla_sim_small",
                             "--port", "0", "--max-seconds", "300"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    try:
        lines, port, deadline = [], None, time.time() + 240
        while port is None and time.time() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            m = re.search(r"listening on ws://127\.0\.0\.1:(\d+)", line)
            port = int(m.group(1)) if m else None
        assert port, "".join(lines)
        rng = np.random.default_rng(3)
        with PolicyClient("127.0.0.1", port) as client:
            meta = client.metadata
            assert (meta["variant"], meta["units"], meta["tactile_format"]) == ("Ex0", "env", None)
            shipped_step = json.load(open(os.path.join(SHIPPED, "export.json")))["step"]
            assert meta["text_instructions"] and meta["step"] == shipped_step
            images = (rng.random((3, 32, 32, 3)) * 255).astype(np.uint8)
            client.slow(images, "stamp inside the red square")
            state = np.array([0.0, 0.3, 0.3, 0, 0, 0, 0, 0.0, -0.3, 0.3, 0, 0, 0, 0], np.float32)
            out = client.fast(state)
            assert out["actions"].shape == (16, 14) and np.isfinite(out["actions"]).all()
            assert out["gate_prob"] == 0.0 and not out["gate_active"]
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0, "".join(lines) + rest
        assert "stopped after" in rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
