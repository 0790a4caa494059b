"""Open-loop action error of a checkpoint on demo frames: how far its first action is from the demo's.

    python -m train.open_loop --model RUN/finetune_Ex3 --demos RUN/demos [--frames 256] [--tasks stamp ...]

For `--frames` random demo frames (slow and fast inputs from the same frame, k = 0) the policy samples an
action chunk; its first action is compared with the scripted demo's action at that frame, in world units:
mean |error| of each arm's target position (mm), yaw (rad) and grip (0-1), over all frames and over the
frames with contact. "hold" is the trivial baseline that commands the measured state (no motion): a policy
that has learned the task must beat it clearly, since the demo's targets lead the state by a few mm per step.
"""
from __future__ import annotations

import argparse
import json
import sys


def action_errors(pred, demo, mask=None) -> dict:
    """{name: mean |pred - demo|} for position (mm), yaw (rad) and grip of each arm; pred, demo `[N, 14]`."""
    import numpy as np
    err = np.abs(np.asarray(pred, np.float64) - np.asarray(demo, np.float64))
    if mask is not None:
        err = err[np.asarray(mask, bool)]
    if err.shape[0] == 0:
        return {}
    out = {}
    for i, arm in enumerate(("left", "right")):
        a = err[:, 7 * i:7 * i + 7]
        out[f"{arm}_pos_mm"] = float(1e3 * np.linalg.norm(a[:, :3], axis=-1).mean())
        out[f"{arm}_yaw_rad"] = float(a[:, 5].mean())
        out[f"{arm}_grip"] = float(a[:, 6].mean())
    return out


def run(model: str, demos: str, frames: int, tasks=None, seed: int = 0, batch: int = 32) -> dict:
    import jax
    import numpy as np

    from train import policy
    from train.dataset import DemoDataset, to_model_batch
    from train.action_space import decode
    from train.normalization import denormalize
    from train.trainer import load_policy

    lp = load_policy(model)
    cfg = lp.cfg
    data = DemoDataset(demos, tasks=tasks, tactile_format=cfg.tactile_format if cfg.uses_touch else None)
    rng = np.random.default_rng(seed)
    preds, demo_actions, states, contact = [], [], [], []
    key = jax.random.PRNGKey(seed)
    for start in range(0, frames, batch):
        b = data.sample(rng, batch, cfg.chunk, dual_stream=False, stats=lp.stats)
        m = to_model_batch(jax.device_put(b))
        cache = policy.slow_stream(lp.params, m["slow"], cfg)
        key, k = jax.random.split(key)
        actions, _ = policy.fast_stream(lp.params, cache, m["fast"], k, cfg)
        s = lp.stats
        state = denormalize(b["fast"]["state"], s.state_mean, s.state_std)
        preds.append(decode(np.asarray(actions[:, :1]), state, s)[:, 0])
        demo_actions.append(decode(b["actions"][:, :1], state, s)[:, 0])
        states.append(state)
        contact.append(b["contact"] > 0.5)
    pred, demo, state, contact = (np.concatenate(x)[:frames] for x in (preds, demo_actions, states, contact))
    return {"model": model, "variant": cfg.variant, "config": cfg.name, "frames": int(pred.shape[0]),
            "contact_frames": int(contact.sum()), "policy": action_errors(pred, demo),
            "hold": action_errors(state, demo), "policy_in_contact": action_errors(pred, demo, contact),
            "hold_in_contact": action_errors(state, demo, contact)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.open_loop", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 2)[2])
    p.add_argument("--model", required=True, help="checkpoint or stage folder (e.g. runs/default/finetune_Ex3)")
    p.add_argument("--demos", required=True, help="demo folder (envs_mjx.generate output)")
    p.add_argument("--tasks", nargs="+", default=None)
    p.add_argument("--frames", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    res = run(a.model, a.demos, a.frames, a.tasks, a.seed)
    print(f"{res['model']} ({res['variant']}, {res['config']}): {res['frames']} demo frames, "
          f"{res['contact_frames']} with contact")
    print(f"{'':18s} " + " ".join(f"{k:>14s}" for k in res["policy"]))
    for name in ("policy", "hold", "policy_in_contact", "hold_in_contact"):
        if res[name]:
            print(f"{name:18s} " + " ".join(f"{v:14.3f}" for v in res[name].values()))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
