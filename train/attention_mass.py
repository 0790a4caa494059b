"""Fig. 3 measured: the share of the action expert's cross-attention mass on the target object's image tokens and on
each camera, before vs during contact, for the state query and the tactile query.

The measure (`attention_shares`): of the condition token's cross-attention (query 0 of the expert, averaged over
layers, heads and Euler steps: `atvla_jax.policy.cross_attention_maps`), the sum of the weights on a set of slow
tokens: the target object's image tokens (`target_token_mask`: the patches a disk of `TARGET_RADIUS` around each
target point covers in each camera, the points being the task's privileged targets), each camera's tokens, and the
text. The weights over the valid tokens sum to 1, so a share is a fraction of the mass; `chance` is the share
uniform attention would give (the set's size over the valid tokens).

The frames (`scripted_frames`): scripted episodes of a task, every `every`-th control step, with the cameras' poses;
the same frames for every model (teacher-forced observations: a model that never reaches contact closed loop still
has contact frames to attend on). Phases (`phases`): `before` = no contact yet in the episode, `during` = the contact
label is on. Queries (`queries_of`): the vanilla model reads with the state token, a direct variant with the
tactile token, a gated variant with either (both forced on every frame) or as its gate decides.
"""
from __future__ import annotations

import numpy as np

TARGET_RADIUS = 0.04  # m: a disk of this radius around a target point marks the target's tokens
PHASES = ("before", "during")
RESAMPLES = 2000


# ---- geometry: which tokens show the target -----------------------------------------------------------------

def project_points(points: np.ndarray, cam_pos: np.ndarray, cam_xmat: np.ndarray, fovy_deg: np.ndarray, image_size: int):
    """World points `[..., K, 3]` into cameras `[..., C, 3]` / `[..., C, 3, 3]` (camera-to-world rotations, MuJoCo's
    `cam_xmat`: the camera looks along its -z, y up) with vertical field of view `fovy_deg [C]`.

    Returns (pixel coordinates `[..., C, K, 2]` as (row, col) with pixel (i, j) covering [i, i+1) x [j, j+1),
    depth along the view axis `[..., C, K]`; <= 0 behind the camera), the convention of `envs_mjx.camera.pixel_dirs`.
    """
    rel = points[..., None, :, :] - cam_pos[..., :, None, :]  # [..., C, K, 3]
    local = np.einsum("...cji,...ckj->...cki", cam_xmat, rel)  # R^T (p - c) in the camera frame
    depth = -local[..., 2]
    t = np.tan(np.deg2rad(np.asarray(fovy_deg, np.float64)) / 2)[:, None]  # square images: the same t across
    safe = np.where(depth > 1e-9, depth, 1e-9)
    col = (local[..., 0] / safe / t + 1.0) * image_size / 2
    row = (1.0 - local[..., 1] / safe / t) * image_size / 2
    return np.stack([row, col], -1), depth


def target_token_mask(points, cam_pos, cam_xmat, fovy_deg, image_size: int, patch: int,
                      radius: float = TARGET_RADIUS) -> np.ndarray:
    """`[..., C, g, g]` bool: the patches (g = image_size / patch per side) a disk of `radius` metres around any of
    the `points [..., K, 3]` touches in each camera (points behind a camera mark nothing)."""
    uv, depth = project_points(points, cam_pos, cam_xmat, fovy_deg, image_size)
    t = np.tan(np.deg2rad(np.asarray(fovy_deg, np.float64)) / 2)[:, None]
    r_pix = np.where(depth > 1e-9, radius / np.maximum(depth, 1e-9) / t * image_size / 2, -1.0)  # [..., C, K]
    g = image_size // patch
    lo = np.arange(g) * patch  # patch a covers rows [a p, (a + 1) p)
    # distance from the projected point to the nearest pixel coordinate of each patch, per axis
    dr = np.maximum(0.0, np.maximum(lo - uv[..., 0:1], uv[..., 0:1] - (lo + patch)))  # [..., C, K, g]
    dc = np.maximum(0.0, np.maximum(lo - uv[..., 1:2], uv[..., 1:2] - (lo + patch)))
    near = dr[..., :, None] ** 2 + dc[..., None, :] ** 2 <= (r_pix ** 2)[..., None, None]  # [..., C, K, g, g]
    return np.any(near & (r_pix > 0)[..., None, None], axis=-3)


def target_points(privileged: np.ndarray, two_arms: bool) -> np.ndarray:
    """The privileged targets `[..., 8]` as points `[..., K, 3]`: the object (one arm) or both arms' objects."""
    p = np.asarray(privileged)
    return np.stack([p[..., 0:3], p[..., 3:6]], -2) if two_arms else p[..., None, 0:3]


# ---- the measure -----------------------------------------------------------------------------------------------

def token_sets(target: np.ndarray, n_tokens: int, camera_names) -> dict[str, np.ndarray]:
    """Token sets `{name: [F, T] bool}` from the target mask `[F, C, g, g]`: "target", one per camera, "text" (every
    token after the image tokens; T = `n_tokens`)."""
    f, c = target.shape[:2]
    per_camera = target.shape[2] * target.shape[3]
    sets = {"target": np.zeros((f, n_tokens), bool)}
    sets["target"][:, : c * per_camera] = target.reshape(f, -1)
    for i, name in enumerate(camera_names):
        sets[name] = np.zeros((f, n_tokens), bool)
        sets[name][:, i * per_camera:(i + 1) * per_camera] = True
    sets["text"] = np.zeros((f, n_tokens), bool)
    sets["text"][:, c * per_camera:] = True
    return sets


def attention_shares(weights: np.ndarray, sets: dict, mask: np.ndarray, query: int = 0) -> dict[str, dict]:
    """Of query token `query`'s weights `[L, F, Hq, S, T]` (mean over layers and heads), the mass on each token set
    `[F, T]`; `mask [F, T]` marks the valid tokens. Returns {name: {"share": [F], "chance": [F]}}."""
    w = np.asarray(weights, np.float64)[:, :, :, query].mean(axis=(0, 2))  # [F, T]
    valid = np.asarray(mask, bool)
    n_valid = np.maximum(valid.sum(1), 1)
    return {name: {"share": np.where(s & valid, w, 0.0).sum(1), "chance": (s & valid).sum(1) / n_valid}
            for name, s in sets.items()}


def phases(contact: np.ndarray, episode: np.ndarray, step: np.ndarray) -> dict[str, np.ndarray]:
    """`{"before": [F] bool, "during": [F] bool}`: frames before the episode's first contact, and frames in contact."""
    contact, episode, step = np.asarray(contact) > 0.5, np.asarray(episode), np.asarray(step)
    first = {e: step[(episode == e) & contact].min() if np.any((episode == e) & contact) else np.inf
             for e in np.unique(episode)}
    before = np.array([s < first[e] for e, s in zip(episode, step)], bool) & ~contact
    return {"before": before, "during": contact}


def cluster_mean_ci(x: np.ndarray, clusters: np.ndarray, resamples: int = RESAMPLES, seed: int = 0):
    """(mean, 95% interval) of `x [F]` by resampling whole clusters (episodes: their frames are not independent)."""
    x, clusters = np.asarray(x, np.float64), np.asarray(clusters)
    if x.size == 0:
        return float("nan"), [float("nan"), float("nan")]
    ids, inverse = np.unique(clusters, return_inverse=True)
    sums, counts = np.bincount(inverse, x), np.bincount(inverse).astype(np.float64)
    draw = np.random.default_rng(seed).integers(len(ids), size=(resamples, len(ids)))
    means = sums[draw].sum(1) / counts[draw].sum(1)
    return float(x.mean()), [float(v) for v in np.quantile(means, [0.025, 0.975])]


def summarize(shares: dict, phase_of: dict, episode: np.ndarray) -> dict:
    """{phase: {set: {"mean", "ci95", "chance", "frames"}}} of one query's shares (`attention_shares`)."""
    out = {}
    for phase, sel in phase_of.items():
        out[phase] = {}
        for name, s in shares.items():
            mean, ci = cluster_mean_ci(s["share"][sel], episode[sel])
            out[phase][name] = {"mean": mean, "ci95": ci, "chance": float(np.mean(s["chance"][sel])) if sel.any()
                                else float("nan"), "frames": int(sel.sum())}
    return out


def queries_of(cfg) -> dict[str, str | None]:
    """{name: `cross_attention_maps` query}: the condition tokens the model can read the slow tokens with."""
    if cfg.tactile_mode == "none":
        return {"state": None}
    if cfg.tactile_mode == "direct":
        return {"tactile": None}
    return {"state": "state", "tactile": "tactile", "gate": None}


# ---- the frames and the model's maps on them (jax) -------------------------------------------------------------

def scripted_frames(env, seed: int, episodes: int, every: int = 4, batch: int = 16) -> dict:
    """Frames of `episodes` scripted episodes of `env` (every `every`-th control step), host numpy, each with
    `episode`, `step`, the cameras' poses (`cam_pos [C, 3]`, `cam_xmat [C, 3, 3]`) and the observation fields;
    `fovy` `[C]`. The reset keys are `envs_mjx.rollout.episode_keys(seed, episodes, task id)`."""
    import jax
    import jax.numpy as jnp
    import envs_mjx.tasks as tasks_lib
    from envs_mjx import rollout

    cams = np.asarray(env.h.cameras)

    def record(state, action):
        obs, d = state.obs, state.data
        return {"images": rollout.to_uint8(obs["images"]), "instruction": obs["instruction"], "state": obs["state"],
                **{f"tactile_{k}": v for k, v in obs["tactile"].items()}, "contact": obs["contact"],
                "privileged": obs["privileged"], "stage": state.stage, "cam_pos": d.cam_xpos[cams],
                "cam_xmat": d.cam_xmat[cams].reshape(-1, 3, 3)}

    run = jax.jit(jax.vmap(lambda k: rollout.episode(env, k, record=record)[1]))
    keys = rollout.episode_keys(seed, episodes, tasks_lib.task_id(env.spec.name))
    parts = []
    for start in range(0, episodes, batch):
        k = keys[start:start + batch]
        n = k.shape[0]
        k = jnp.concatenate([k, jnp.repeat(k[-1:], batch - n, 0)]) if n < batch else k
        frames = jax.device_get(run(k))
        parts.append({name: np.asarray(v)[:n, ::every] for name, v in frames.items()})
    data = {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}
    e, t = data["state"].shape[:2]
    flat = {name: v.reshape(e * t, *v.shape[2:]) for name, v in data.items()}
    flat["episode"] = np.repeat(np.arange(e), t)
    flat["step"] = np.tile(np.arange(t) * every, e)
    flat["fovy"] = np.asarray(env.mj_model.cam_fovy[cams], np.float64)
    return flat


def model_maps(lp, frames: dict, key, query: str | None, batch: int = 64):
    """The condition token's cross-attention `[F, T]` (mean over layers, heads and Euler steps) and the token mask
    `[F, T]` of model `lp` (`train.trainer.LoadedPolicy`) on `frames`."""
    import jax
    from atvla_jax import policy as model
    from train.normalization import normalize

    cfg, stats = lp.cfg, lp.stats
    n = frames["state"].shape[0]
    weights, masks = [], []
    for start in range(0, n, batch):
        sl = slice(start, start + batch)
        obs = {"images": frames["images"][sl].astype(np.float32) / 255.0, "instruction": frames["instruction"][sl],
               "state": normalize(frames["state"][sl], stats.state_mean, stats.state_std).astype(np.float32)}
        if cfg.privileged_dim:
            obs["privileged"] = normalize(frames["privileged"][sl], stats.privileged_mean,
                                          stats.privileged_std).astype(np.float32)
        if cfg.uses_touch:
            touch = frames[f"tactile_{cfg.tactile_format}"][sl]
            obs["tactile"] = {cfg.tactile_format: touch.astype(np.float32) / (255.0 if touch.dtype == np.uint8 else 1.0)}
        out = model.cross_attention_maps(lp.params, obs, jax.random.fold_in(key, start), cfg, query=query)
        w = jax.device_get(out["weights"][:, :, :, 0].mean(axis=(0, 2)))  # [B, T]: only the condition token
        weights.append(np.asarray(w))
        masks.append(np.asarray(out["mask"]))
    return np.concatenate(weights), np.concatenate(masks)


def measure(lp, frames: dict, two_arms: bool, camera_names, key) -> dict:
    """Fig. 3's numbers for one model on one task's frames (JSON-ready):
    {"queries": {query: {phase: {set: {"mean", "ci95", "chance", "frames"}}}},
     "per_frame": {"episode": [F], "before"/"during": [F] bool, "share": {query: {set: [F]}}, "chance": {set: [F]}},
     "examples": {phase: one frame's "images" [C, H, W, 3] uint8, "target" mask [C, g, g], "heat" {query: [C, g, g]}}}."""
    cfg = lp.cfg
    g = cfg.image_size // cfg.patch_size
    target = target_token_mask(target_points(frames["privileged"], two_arms), frames["cam_pos"], frames["cam_xmat"],
                               frames["fovy"], cfg.image_size, cfg.patch_size)
    phase_of = phases(frames["contact"], frames["episode"], frames["step"])
    picks = {p: int(np.flatnonzero(sel)[len(np.flatnonzero(sel)) // 2]) for p, sel in phase_of.items() if sel.any()}
    per_frame = {"episode": frames["episode"].tolist(), **{p: sel.tolist() for p, sel in phase_of.items()},
                 "share": {}, "chance": {}}
    out = {"frames": int(len(frames["episode"])), "episodes": int(len(np.unique(frames["episode"]))), "queries": {},
           "cameras": list(camera_names),
           "per_frame": per_frame,
           "examples": {p: {"images": frames["images"][i].tolist(), "target": target[i].tolist(), "heat": {}}
                        for p, i in picks.items()}}
    for name, query in queries_of(cfg).items():
        w, mask = model_maps(lp, frames, key, query)
        sets = token_sets(target, w.shape[1], camera_names)
        # attention_shares reads [L, F, Hq, S, T]: the maps are already reduced to the condition token
        shares = attention_shares(w[None, :, None, None, :], sets, mask)
        out["queries"][name] = summarize(shares, phase_of, frames["episode"])
        per_frame["share"][name] = {s: v["share"].tolist() for s, v in shares.items()}
        per_frame["chance"] = {s: v["chance"].tolist() for s, v in shares.items()}
        for p, i in picks.items():
            out["examples"][p]["heat"][name] = w[i, : cfg.n_image_tokens].reshape(cfg.n_cameras, g, g).tolist()
    return out
