"""Does the policy steer towards the object it sees? Its planned chunk from a gripper placed beside the object.

The off-path handover (`train.handover --shifts`) says the policy's misses go down where they are; this asks it
directly, with no physics and no oracle: on `episodes` reset scenes of a one-arm task (the eval's reset keys), the
right gripper is placed (`Env.posed_observation`: kinematics and a render) `height` above the task's target (the
privileged layout's xyz, the point the oracle's pads go to) and `offset` beside it in x-y, a direction drawn per
scene, with the oracle's grasp yaw. The policy plans one chunk there (slow stream on that render, fast stream on
that state, the same noise for every offset of a scene), and its absolute targets at chunk step `k` give:

  - `gain`: the x-y step towards the target at step k over the offset (1: the whole offset corrected by then;
    0: no correction; < 0: away), its mean and the share of scenes with gain > 0.5;
  - `sideways_mm`: the x-y step across the offset's direction, `descent_mm`: how far it goes down;
  - with `--blind` also `gain_state_only`: the same state, but the images of the gripper placed right above the
    target (offset 0, same height): what the state alone steers. `gain - gain_state_only` is what the images add,
    and `image_effect_mm` how far the two image sets move the planned point (xyz) apart.

A policy that reads its images steers with gain near 1 for the offsets the demos would correct, and the images
carry that (`gain_state_only` ~ 0); one that descends where it is has gain ~ 0 at every offset.

    python -m train.servo_gain --model checkpoints/vanilla_sim_small --task pick_place --offsets 0 1 2 3 4 \
        --heights 4 8 --episodes 200 --blind --json docs/data/learn/servo_gain_pick_place_66k.json [--picture P.png]
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from train.failure_modes import CANDIDATES
from train.image_sensitivity import RIGHT_POS  # the right arm's x, y, z in the 14-D state / action

_DIRECTION_SALT = 0x5E7  # folds the reset key into each scene's offset direction


def posed_pose(home, privileged, offset_xy, height):
    """Pose joints `[2, 6]`: `home [2, 6]` with the right arm at the target (`privileged[:3]`) + `offset_xy [2]`
    in x-y + `height` in z, its yaw the grasp yaw (`privileged[3:5]` = cos, sin); the left arm at home."""
    import jax.numpy as jnp
    right = jnp.concatenate([privileged[:2] + offset_xy, privileged[2:3] + height])
    return home.at[1, :3].set(right).at[1, 5].set(jnp.arctan2(privileged[4], privileged[3]))


def posed_obs(env, state, reset_key, offset_m, height_m):
    """The observation of `state`'s scene (the reset of `reset_key`) with the right gripper posed `height_m` above
    the target and `offset_m` beside it along the scene's `direction` (`posed_pose`; the render's key folded from
    `reset_key`, so every offset of a scene is rendered alike)."""
    import jax
    import jax.numpy as jnp

    from envs_mjx.env import HOME_ACTION
    home = jnp.asarray(HOME_ACTION.reshape(2, 7)[:, :6])
    pose = posed_pose(home, state.obs["privileged"], offset_m * direction(reset_key), height_m)
    return env.posed_observation(state, pose, jax.random.fold_in(reset_key, 1))


def steer(step, u) -> dict:
    """The planned step `[3]` (target minus the gripper's position, m) of a gripper placed along the unit x-y
    direction `u [2]` from the target, in parts: {"toward_m": along -u (towards the target), "across_m": |across
    u|, "descent_m": down, "xy_m": the x-y step's length}."""
    import jax.numpy as jnp
    return {"toward_m": -jnp.dot(step[:2], u), "across_m": jnp.abs(step[0] * u[1] - step[1] * u[0]),
            "descent_m": -step[2], "xy_m": jnp.linalg.norm(step[:2])}


def chunk_step_xyz(lp, images, instruction, state, key, k: int):
    """The right arm's planned absolute x, y, z `[3]` at chunk step `k` of one chunk (jittable): the slow stream
    on `images [C, H, W, 3]` and `instruction`, the fast stream on the raw `state [14]`."""
    from train import policy
    from train.action_space import decode
    from train.normalization import normalize
    stats, cfg = lp.stats, lp.cfg
    cache = policy.slow_stream(lp.params, {"images": images[None], "instruction": instruction[None]}, cfg,
                               lp.compute)
    actions, _ = policy.fast_stream(lp.params, cache, {"state": normalize(state, stats.state_mean,
                                                                          stats.state_std)[None]},
                                    key, cfg, lp.compute)
    return decode(actions[0], state, stats)[k, RIGHT_POS]


def draw_views(env, task: str, reset_key, offsets_cm, height_cm: float, path: str) -> str:
    """A picture of what the policy is shown: the three cameras (rows: one per offset, the first direction of
    scene `reset_key`) of the gripper posed `height_cm` above the target, written to `path` (PNG)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from envs_mjx.episode_video import CAMERAS
    s = env.reset(reset_key)
    fig, axes = plt.subplots(len(offsets_cm), len(CAMERAS), figsize=(2.2 * len(CAMERAS), 2.2 * len(offsets_cm)),
                             squeeze=False)
    for i, o in enumerate(offsets_cm):
        obs = posed_obs(env, s, reset_key, o / 100.0, height_cm / 100.0)
        for j, name in enumerate(CAMERAS):
            ax = axes[i, j]
            ax.imshow(np.clip(np.asarray(obs["images"][j]), 0, 1), interpolation="nearest")
            ax.set_xticks([]), ax.set_yticks([])
            if i == 0:
                ax.set_title(name, fontsize=9)
            if j == 0:
                ax.set_ylabel(f"{o:g} cm beside", fontsize=9)
    fig.suptitle(f"{task}: the right gripper {height_cm:g} cm above the target", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def describe(row: dict) -> str:
    """One row of `servo_gain` as a line of text."""
    if row["offset_cm"] > 0:
        head = (f"gain {row['gain_mean']:+.2f} (median {row['gain_median']:+.2f}, > 0.5 in {row['steer_share']:.2f})"
                + (f", state only {row['gain_state_only_mean']:+.2f}, the images move it "
                   f"{row['image_effect_mm']:.1f} mm" if "image_effect_mm" in row else ""))
    else:
        head = f"x-y step {row['xy_step_mm']:.1f} mm"
    return f"{head}; across {row['sideways_mm']:.1f} mm, down {row['descent_mm']:.1f} mm"


def direction(reset_key):
    """The unit x-y direction `[2]` a scene's gripper is placed along (folded from its reset key)."""
    import jax
    import jax.numpy as jnp
    theta = jax.random.uniform(jax.random.fold_in(reset_key, _DIRECTION_SALT), (), maxval=2 * jnp.pi)
    return jnp.stack([jnp.cos(theta), jnp.sin(theta)])


def servo_gain(model: str, task: str, offsets_cm=(0, 1, 2, 3, 4), heights_cm=(4, 8), episodes: int = 200,
               seed: int = 1000, k: int = 15, blind: bool = False, batch: int = 100,
               picture: str | None = None) -> dict:
    """The rows of the module docstring: {"rows": [{offset_cm, height_cm, gain_mean, gain_median, steer_share,
    sideways_mm, descent_mm, xy_step_mm (the x-y step's length), [gain_state_only_mean, ...]}], ...}."""
    import jax
    import jax.numpy as jnp

    import envs_mjx
    from train.evaluate import episode_keys, task_salt
    from train.trainer import load_policy

    lp = load_policy(model)
    if lp.cfg.privileged_dim or lp.cfg.uses_touch:
        raise SystemExit(f"servo_gain: {model} reads privileged or tactile inputs; this test is for a vision policy")
    if not 0 <= k < lp.cfg.chunk:
        raise SystemExit(f"servo_gain: --step {k}: expected 0 <= k < the chunk ({lp.cfg.chunk})")
    env = envs_mjx.make(task, image_size=lp.cfg.image_size)
    if env.spec.two_arms:
        raise SystemExit(f"servo_gain: {task!r} is a two-arm task; the test places the right arm of a one-arm task")
    keys = episode_keys(seed, task_salt(task), episodes, batch)
    if picture:
        print(f"[servo_gain] wrote {draw_views(env, task, keys[0][1][0], offsets_cm, heights_cm[0], picture)}")

    def scene(reset_key, policy_key, offset, height):
        s = env.reset(reset_key)
        u = direction(reset_key)
        off = posed_obs(env, s, reset_key, offset, height)
        here = off["state"][RIGHT_POS]
        step = chunk_step_xyz(lp, off["images"], off["instruction"], off["state"], policy_key, k) - here
        out = steer(step, u)
        if blind:  # the same state, the images of the gripper right above the target
            on = posed_obs(env, s, reset_key, 0.0, height)
            sb = chunk_step_xyz(lp, on["images"], off["instruction"], off["state"], policy_key, k) - here
            out["toward_state_only_m"] = -jnp.dot(sb[:2], u)
            out["image_effect_m"] = jnp.linalg.norm(step - sb)  # how far the images alone move the planned point
        return out

    run = jax.jit(jax.vmap(scene, in_axes=(0, 0, None, None)))
    rows = []
    for h in heights_cm:
        for o in offsets_cm:
            parts = [jax.device_get(run(r, p, o / 100.0, h / 100.0)) for p, r in keys]
            res = {name: np.concatenate([x[name] for x in parts])[:episodes] for name in parts[0]}
            row = {"offset_cm": o, "height_cm": h, "sideways_mm": float(1e3 * res["across_m"].mean()),
                   "descent_mm": float(1e3 * res["descent_m"].mean()), "xy_step_mm": float(1e3 * res["xy_m"].mean())}
            if o > 0:
                gain = res["toward_m"] / (o / 100.0)
                row.update(gain_mean=float(gain.mean()), gain_median=float(np.median(gain)),
                           gain_se=float(gain.std(ddof=1) / np.sqrt(len(gain))), steer_share=float((gain > 0.5).mean()))
                if blind:
                    g0 = res["toward_state_only_m"] / (o / 100.0)
                    row.update(gain_state_only_mean=float(g0.mean()), gain_state_only_median=float(np.median(g0)),
                               image_effect_mm=float(1e3 * res["image_effect_m"].mean()))
            rows.append(row)
            print(f"[servo_gain] {task} h={h:g}cm offset {o:g}cm: {describe(row)}", flush=True)
    return {"model": model, "step": lp.meta["step"], "sha256": lp.meta["sha256"], "task": task, "eval_seed": seed,
            "episodes": episodes, "chunk_step": k, "rows": rows}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.servo_gain", description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True, help="checkpoint or stage folder")
    p.add_argument("--task", default="pick_place", choices=sorted(CANDIDATES), help="a one-arm task")
    p.add_argument("--offsets", nargs="+", type=float, default=[0, 1, 2, 3, 4], metavar="CM")
    p.add_argument("--heights", nargs="+", type=float, default=[4, 8], metavar="CM")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--batch", type=int, default=100)
    p.add_argument("--seed", type=int, default=1000, help="eval seed (the reset keys of train.main eval)")
    p.add_argument("--step", type=int, default=15, help="the chunk step read (default: the 16th, the last executed)")
    p.add_argument("--blind", action="store_true", help="also the state alone (images of the on-target pose)")
    p.add_argument("--json", default=None)
    p.add_argument("--picture", default=None,
                   help="PNG of the first scene's camera views at each offset (first height)")
    args = p.parse_args(argv)
    if any(o < 0 for o in args.offsets) or any(h < 0 for h in args.heights):
        raise SystemExit("servo_gain: --offsets and --heights are distances >= 0 (cm)")
    out = servo_gain(args.model, args.task, args.offsets, args.heights, args.episodes, args.seed, args.step,
                     args.blind, args.batch, args.picture)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
        print(f"[servo_gain] wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
