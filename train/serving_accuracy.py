"""`python -m train.serving_accuracy`: `atvla_jax.bench.serving_accuracy` on a checkpoint, over demo frames.

    python -m train.serving_accuracy --model checkpoints/vanilla_sim_small --demos runs/acc_demos --obs 256
    python -m train.serving_accuracy --model checkpoints/vanilla_sim_small            # random valid inputs
    python -m train.serving_accuracy --model T --student runs/distill1 --demos D     # + a distilled student's rows

The checkpoint's weights (its EMA when it has one) and normalization stats (the state is normalized as the eval
does; the actions come out normalized, so errors are in units of the action std). With `--demos`, the observations
are demo frames (`DemoDataset.sample`, the slow and fast inputs of the same frame); without, random valid inputs.
`--student` (a `train.distill` checkpoint of the same config) adds its rows, served as its checkpoint says (its
few Euler steps), in f32 and bf16, against the model's references on the same noise.
"""
from __future__ import annotations

import argparse
import sys


def demo_batches(demos: str, lp, n_obs: int, batch: int, seed: int) -> list[dict]:
    """`n_obs` demo frames in batches of `batch`, as the policy reads them (state normalized with the checkpoint's
    stats; the slow and fast inputs of one frame)."""
    import jax
    import numpy as np

    from train.dataset import DemoDataset, to_model_batch

    cfg = lp.cfg
    ds = DemoDataset(demos, tactile_format=cfg.tactile_format if cfg.uses_touch else None,
                     privileged=cfg.privileged_dim > 0)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(max(1, n_obs // batch)):
        b = to_model_batch(jax.tree.map(jax.numpy.asarray, ds.sample(rng, batch, cfg.chunk, False, lp.stats)))
        out.append({**b["slow"], **b["fast"]})
    return out


def main(argv=None) -> int:
    from atvla_jax.bench import serving_accuracy as acc

    p = argparse.ArgumentParser(prog="python -m train.serving_accuracy", description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True, help="checkpoint or stage folder")
    p.add_argument("--demos", default=None, help="demo folder (envs_mjx.generate); default: random valid inputs")
    p.add_argument("--student", default=None, help="a distilled student of --model (python -m train.distill)")
    acc.add_common_args(p)
    args = p.parse_args(argv)
    import jax

    from train.trainer import load_policy

    lp = load_policy(args.model)
    if args.demos:
        batches, inputs = demo_batches(args.demos, lp, args.obs, args.batch, args.seed), f"demo frames of {args.demos}"
    else:
        batches, inputs = acc.random_batches(lp.cfg, args.obs, args.batch, args.seed), "random observations"
    others = {}
    if args.student:
        st = load_policy(args.student)
        if st.cfg != lp.cfg:
            raise SystemExit(f"--student {args.student}: its model config differs from --model's")
        name = f"student {st.compute.euler_steps or st.cfg.flow_steps} step(s)"
        fields = {"euler_steps": st.compute.euler_steps}
        others = {f"f32 {name}": (st.params, fields), f"bf16 {name}": (st.params, {**fields, "dtype": "bfloat16"})}
    result = acc.measure(lp.params, lp.cfg, batches, jax.random.key(args.seed + 1),
                         acc.selected(args.options, jax.default_backend()), others=others)
    acc.write_report(result, args.json or "serving_accuracy.json", model=f"{args.model} (step {lp.meta['step']}, "
                     f"{lp.weights} weights, {lp.cfg.name} {lp.cfg.variant})", inputs=inputs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
