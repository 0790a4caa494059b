"""How much the actions depend on the images: the image-swap test, beside the noise it is compared with.

On a batch of demo frames, the action chunk is sampled three times with the same state (and touch):
  own     = fast(slow(images_i, instruction_i), state_i, noise)
  swapped = fast(slow(images_j, instruction_i), state_i, noise)     j = another frame of the batch (roll by 1)
  renoise = fast(slow(images_i, instruction_i), state_i, noise')
and the mean per-step position difference of the right and left grippers is reported in mm:
`image_mm` = |own - swapped|, `noise_mm` = |own - renoise|. A policy that reads its cameras has `image_mm`
of the order of the spread of the demos' chunks (`target_mm`: |target_i - target_j| of the same pairs); a
"copycat" policy that predicts from the state alone has `image_mm` ~ 0. `cache_change` is the relative
norm of the change of the SlowCache keys and values under the swap, `image_change` that of the images.
`error_mm` is the open-loop error of the sampled chunk against the demo's. With a privileged probe
(`cfg.aux_privileged`) and a privileged dataset, `probe_object_mm` / `probe_goal_mm` are how far the probe's
readout of the slow tokens is from the true object position (xyz) and goal (xy) of one-arm tasks (for
two-arm tasks, the left and the first two coordinates of the right target). Run it on held-out demos (another
`--seed`) beside the training demos to see whether perception and actions generalize.

    python -m train.image_sensitivity --model RUN/pretrain --demos DIR [--frames 64] [--json PATH]
"""
from __future__ import annotations

import argparse
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx.env import GRIP_DIMS
from train import policy
from train.normalization import NormStats

POS_DIMS = np.array([0, 1, 2, 7, 8, 9])  # x, y, z of the left and right grippers in the 14-D action


def _rel(a, b) -> jax.Array:
    return jnp.linalg.norm((a - b).ravel()) / jnp.maximum(jnp.linalg.norm(b.ravel()), 1e-12)


def _cache_change(swapped, own) -> jax.Array:
    """Mean relative change of the cache's float leaves (a SlowCache: keys and values; a baseline's: its own)."""
    pairs = [(a, b) for a, b in zip(jax.tree.leaves(swapped), jax.tree.leaves(own))
             if jnp.issubdtype(a.dtype, jnp.floating)]
    return sum(_rel(a, b) for a, b in pairs) / len(pairs)


def _pos_mm(delta_norm: jax.Array, stats: NormStats) -> jax.Array:
    """Normalized chunk differences `[B, H, 14]` -> mean gripper-position distance in mm (per arm, then mean)."""
    d = delta_norm[..., POS_DIMS] * jnp.asarray(stats.action_std)[..., POS_DIMS]  # metres (relative or absolute alike)
    d = d.reshape(*d.shape[:-1], 2, 3)
    return 1000.0 * jnp.mean(jnp.linalg.norm(d, axis=-1))


def probe_error(params, slow: dict, target: jax.Array, cfg, std) -> jax.Array:
    """The privileged probe's readout of the slow tokens of `slow` minus the normalized `target` `[B, P]`, in the
    target's units (metres for positions; `std`: the privileged stats' std) `[B, P]`."""
    tokens, mask = policy.model.slow_tokens(params["slow"], slow, cfg)
    return (policy.model.privileged_probe(params["privileged_probe"], tokens, mask) - target) * jnp.asarray(std)


def probe_errors_mm(params, slow: dict, target: jax.Array, cfg, std) -> dict:
    """`probe_error` in mm, averaged over the frames: `object_mm` over the object's xyz, `goal_mm` over the goal's xy."""
    err = probe_error(params, slow, target, cfg, std)
    return {"object_mm": 1000.0 * jnp.mean(jnp.linalg.norm(err[:, :3], axis=-1)),
            "goal_mm": 1000.0 * jnp.mean(jnp.linalg.norm(err[:, 5:7], axis=-1))}


RIGHT_POS = POS_DIMS[3:]  # the right gripper's x, y, z in the 14-D state
RIGHT_GRIP = GRIP_DIMS[1]  # its grip (1 = closed)


def probe_error_by_distance(params, batch: dict, cfg, stats: NormStats, edges=(0.0, 0.03, 0.06, 0.1, 0.2, 10.0)) -> list:
    """The probe's object error on each frame, binned by how far the right gripper is from the object then.

    A slow stream that reads the object's position better when the gripper is close (its wrist camera sees it at
    many times the head camera's scale) shows falling errors towards the first bin; the policy could then correct
    its approach on the way down. Rows `{"from_mm", "to_mm", "frames", "object_mm", "open_frames", "open_object_mm"}`
    (means over the bin's frames; `open_*`: only frames whose right gripper is open, the approach, not the hold)."""
    target = batch["aux_privileged"]
    err = np.linalg.norm(np.asarray(probe_error(params, batch["slow"], target, cfg, stats.privileged_std))[:, :3], axis=-1)
    truth = np.asarray(target) * np.asarray(stats.privileged_std) + np.asarray(stats.privileged_mean)
    state = np.asarray(batch["fast"]["state"]) * np.asarray(stats.state_std) + np.asarray(stats.state_mean)
    dist = np.linalg.norm(state[:, RIGHT_POS] - truth[:, :3], axis=-1)
    open_grip = state[:, RIGHT_GRIP] < 0.5
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (dist >= lo) & (dist < hi)
        rows.append({"from_mm": 1000 * lo, "to_mm": 1000 * hi, "frames": int(m.sum()),
                     "object_mm": float(1000 * err[m].mean()) if m.any() else None,
                     "open_frames": int((m & open_grip).sum()),
                     "open_object_mm": float(1000 * err[m & open_grip].mean()) if (m & open_grip).any() else None})
    return rows


def _measure(params, batch, key, cfg, stats, cameras=None):
    slow, fast = batch["slow"], batch["fast"]
    rolled = jnp.roll(slow["images"], 1, axis=0)  # [B, C, H, W, 3]
    if cameras is not None:  # swap only these cameras' images; the others stay the frame's own
        keep = ~np.isin(np.arange(slow["images"].shape[1]), cameras)
        rolled = jnp.where(jnp.asarray(keep)[None, :, None, None, None], slow["images"], rolled)
    swapped = {**slow, "images": rolled}
    k1, k2 = jax.random.split(key)
    cache = policy.slow_stream(params, slow, cfg)
    cache_sw = policy.slow_stream(params, swapped, cfg)
    own, _ = policy.fast_stream(params, cache, fast, k1, cfg)
    sw, _ = policy.fast_stream(params, cache_sw, fast, k1, cfg)
    re, _ = policy.fast_stream(params, cache, fast, k2, cfg)
    target = batch["actions"]
    probe = {}
    if "privileged_probe" in params and "aux_privileged" in batch:  # how well the slow tokens locate the object
        errors = probe_errors_mm(params, slow, batch["aux_privileged"], cfg, stats.privileged_std)
        probe = {f"probe_{k}": v for k, v in errors.items()}
    return {**probe,
        "image_mm": _pos_mm(own - sw, stats),
        "noise_mm": _pos_mm(own - re, stats),
        "target_mm": _pos_mm(target - jnp.roll(target, 1, axis=0), stats),
        "error_mm": _pos_mm(own - target, stats),
        "cache_change": _cache_change(cache_sw, cache),
        "image_change": _rel(swapped["images"], slow["images"]),
    }


def image_sensitivity(params, batch: dict, key, cfg: policy.Config, stats: NormStats, cameras=None) -> dict:
    """The swap test on a model batch (`train.dataset.to_model_batch` of a `DemoDataset.sample`); floats.
    `cameras`: indices of the cameras whose images are swapped (None: all of them)."""
    return {k: float(v) for k, v in jax.device_get(_measure(params, batch, key, cfg, stats, cameras)).items()}


def probe_batch(dataset, frames: int, cfg: policy.Config, stats: NormStats, seed: int = 12345) -> dict:
    """A fixed batch of `frames` demo frames (its own rng, so it never depends on the training batches)."""
    from train.dataset import to_model_batch
    host = dataset.sample(np.random.default_rng(seed), frames, cfg.chunk, False, stats)
    return to_model_batch(jax.tree.map(jnp.asarray, host))


def _fields(root: str) -> dict:
    with open(f"{root}/manifest.json") as f:
        return json.load(f).get("fields", {})


def main(argv=None) -> int:
    from train.dataset import DemoDataset
    from train.trainer import load_policy
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="stage folder or checkpoint")
    p.add_argument("--demos", required=True, help="demo folder (held-out demos for a held-out measure)")
    p.add_argument("--tasks", nargs="+", default=None)
    p.add_argument("--frames", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    p.add_argument("--per-camera", action="store_true",
                   help="also swap each camera alone (envs_mjx.scene.CAMERA_NAMES order): which view moves the actions")
    p.add_argument("--probe-by-distance", action="store_true",
                   help="the probe's object error binned by the right gripper's distance to the object (one-arm tasks)")
    a = p.parse_args(argv)
    lp = load_policy(a.model)
    ds = DemoDataset(a.demos, tasks=a.tasks or lp.meta["extra"].get("tasks"),
                     tactile_format=lp.cfg.tactile_format if lp.cfg.uses_touch else None,
                     privileged=lp.cfg.reads_privileged and "privileged" in _fields(a.demos))
    batch = probe_batch(ds, a.frames, lp.cfg, lp.stats, seed=a.seed)
    out = image_sensitivity(lp.params, batch, jax.random.PRNGKey(a.seed), lp.cfg, lp.stats)
    if a.per_camera:
        from envs_mjx.scene import CAMERA_NAMES
        for k in range(lp.cfg.n_cameras):
            name = CAMERA_NAMES[k] if k < len(CAMERA_NAMES) else str(k)
            one = image_sensitivity(lp.params, batch, jax.random.PRNGKey(a.seed), lp.cfg, lp.stats, cameras=(k,))
            out[f"camera_{name}"] = {key: one[key] for key in ("image_mm", "cache_change", "image_change")}
    if a.probe_by_distance:
        out["probe_object_by_distance"] = probe_error_by_distance(lp.params, batch, lp.cfg, lp.stats)
    out.update(model=a.model, demos=a.demos, frames=a.frames, step=lp.meta.get("step"))
    print(json.dumps(out, indent=1))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
