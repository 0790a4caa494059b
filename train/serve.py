"""`python -m train.serve`: serve a trained checkpoint over websockets (`atvla_jax.serve`), in robot units.

    python -m train.serve --checkpoint checkpoints/vanilla_sim_small --port 8000
    python -m train.serve --bench [--checkpoint DIR] [--iters 300] [--json docs/data/serve/bench_cpu.json]

`load` builds the server's `Runtime` of a checkpoint folder (a stage, an export such as
checkpoints/vanilla_sim_small): its weights, normalization stats and tokenizer, raw robot state in and absolute
env targets out. The protocol, the endpoints and the bench are `atvla_jax.serve`'s (its client:
`atvla_jax.client`).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys

from atvla_jax.serve import PolicyServer, Runtime, Units, bench, print_bench

SHIPPED = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "checkpoints",
                       "vanilla_sim_small")


def load(checkpoint: str, weights: str = "auto", warmup: bool = True, compute=None) -> Runtime:
    """A `Runtime` of a checkpoint folder: the checkpoint's normalization stats and tokenizer; robot units in and
    out (`atvla_jax.serve`'s module doc). `compute`: a `config.Compute` (default: the checkpoint's own)."""
    from envs_mjx import language
    from train.action_space import decode
    from train.evaluate import EvalConfig
    from train.normalization import normalize
    from train.trainer import load_policy

    lp = load_policy(checkpoint, weights)
    stats, cfg = lp.stats, lp.cfg

    def prepare(inputs):
        out = {**inputs, "state": normalize(inputs["state"], stats.state_mean, stats.state_std)}
        if cfg.privileged_dim:
            out["privileged"] = normalize(inputs["privileged"], stats.privileged_mean, stats.privileged_std)
        return out

    tok = lp.meta["extra"].get("tokenizer")
    tokenizer = language.Tokenizer.from_dict(tok) if tok else None
    info = {"checkpoint": os.path.normpath(checkpoint), "step": lp.meta["step"], "weights": lp.weights,
            "tasks": lp.meta["extra"].get("tasks", [])}
    return Runtime(lp.params, cfg, units=Units("env", prepare, lambda a, s: decode(a, s, stats)),
                   tokenize=tokenizer.encode if tokenizer else None, info=info, warmup=warmup,
                   slow_ratio=EvalConfig().slow_ratio, compute=compute or lp.compute)


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m train.serve", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=None, help=f"checkpoint or stage folder (--bench default: {SHIPPED})")
    p.add_argument("--weights", default="auto", choices=("auto", "ema", "params"))
    p.add_argument("--host", default="127.0.0.1", help="interface to listen on (default: %(default)s)")
    p.add_argument("--port", type=int, default=8000, help="0 = any free port (printed)")
    p.add_argument("--max-seconds", type=float, default=None, help="stop by itself after this long")
    p.add_argument("--compute-thread", action="store_true",
                   help="compute on a worker thread (a long compile never stalls the socket loop; ~0.1-0.5 ms more "
                        "per call on 2 cores) instead of on the event loop")
    p.add_argument("--bench", action="store_true", help="measure the transport overhead on localhost and exit")
    p.add_argument("--iters", type=int, default=300, help="bench: timed fast calls")
    p.add_argument("--json", default="docs/data/serve/bench_cpu.json", help="bench: where to write the figures")
    return p.parse_args(argv)


def main(argv=None) -> int:
    a = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[serve] %(message)s")
    if not a.checkpoint and not a.bench:
        print("error: --checkpoint DIR is required (or --bench)", file=sys.stderr)
        return 2
    runtime = load(a.checkpoint or SHIPPED, a.weights)
    m = runtime.metadata
    print(f"[serve] {m['config']} {m['variant']} from {m.get('checkpoint')} (step {m.get('step')}); compiled in "
          + ", ".join(f"{k} {v:.1f} s" for k, v in runtime.compile_seconds.items()), flush=True)
    if a.bench:
        result = bench(runtime, iters=a.iters, compute_thread=a.compute_thread)
        print_bench(result)
        if a.json:
            os.makedirs(os.path.dirname(a.json) or ".", exist_ok=True)
            with open(a.json, "w") as f:
                json.dump(result, f, indent=1)
            print(f"[serve] wrote {a.json}")
        return 0
    server = PolicyServer(runtime, a.host, a.port, max_seconds=a.max_seconds, compute_thread=a.compute_thread).start()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: server.request_stop())
    print(f"[serve] listening on ws://{a.host}:{server.port}", flush=True)
    while not server.wait(0.5):  # short waits: the signal handlers run in this thread
        pass
    server.stop()
    print(f"[serve] stopped after {server.requests} requests", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
