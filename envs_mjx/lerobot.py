"""Demo shards <-> LeRobot-format datasets (the v2.1 layout: parquet frames, MP4 camera videos, JSON meta).

    python -m envs_mjx.lerobot export --demos DIR --out DATASET [--codec lossless|h264|av1]
    python -m envs_mjx.lerobot import --dataset DATASET --out DIR      # shards `train` reads (--demos DIR)

A dataset written by `export`:
    meta/info.json            codebase_version v2.1, fps (25 = 1 / control_dt), features (dtype, shape, names;
                              video info), path templates, totals, splits
    meta/episodes.jsonl       {"episode_index", "tasks": [instruction text], "length", "atvla_task", "atvla_task_id"}
    meta/tasks.jsonl          {"task_index", "task": instruction text}
    meta/episodes_stats.jsonl per episode and feature: min, max, mean, std, count (images per channel in [0, 1])
    meta/atvla.json           our manifest (tasks, seed, horizon, tokenizer, stage names, field dtypes, codec), so
                              `import` restores the shard format exactly
    data/chunk-000/episode_000000.parquet   one row per frame (FRAME_FEATURES below + timestamp, frame_index,
                                            episode_index, index, task_index, next.done)
    videos/chunk-000/observation.images.<camera>/episode_000000.mp4   one video per camera (head, left_wrist,
                                            right_wrist), [H, W, 3] RGB at fps
Multi-dimensional features (force6d [4, 6], marker2d [4, 63, 2], vt_image [4, 16, 16, 3] uint8) are nested
fixed-size lists in the parquet file, exact. Only the valid frames of an episode are written (`length`);
`import` pads each task's episodes to the longest with the last frame and writes `length`.

Codecs (`--codec`): "lossless" (default; H.264 RGB at qp 0 via libx264rgb: frames come back bit-exact; not every
player shows 4:4:4 RGB H.264), "h264" (libx264 yuv444p at qp 0: frames within 2 levels of 255, RGB <-> YUV
rounding), "av1" (libsvtav1 yuv420p, LeRobot's own default: small files, lossy; chroma is halved, which on 32 px
cameras is visible), "h264_420" (libx264 yuv420p, crf 18: what every player shows; lossy, chroma halved; the
episode videos of `envs_mjx.episode_video` use it). Needs the `lerobot` extra: pyarrow (parquet) and av (PyAV, FFmpeg's codecs).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from envs_mjx.env import ARM_AXES, ARMS

CODEBASE_VERSION = "v2.1"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
CAMERAS = ("head", "left_wrist", "right_wrist")  # = envs_mjx.scene.CAMERA_NAMES (docs/interfaces.md order)
POSE_NAMES = [f"{arm}_{d}" for arm in ARMS for d in ARM_AXES]
# Our per-frame shard fields -> LeRobot feature keys (names for the 14-D layouts of docs/interfaces.md).
FRAME_FEATURES = {
    "state": ("observation.state", POSE_NAMES),
    "action": ("action", POSE_NAMES),
    "force6d": ("observation.tactile.force6d", ["pad", "normal_xyz+tangential_xyz"]),
    "marker2d": ("observation.tactile.marker2d", ["pad", "marker", "displacement_xy"]),
    "vt_image": ("observation.tactile.vt_image", ["pad", "height", "width", "channels"]),
    "contact": ("observation.contact", None),
    "privileged": ("observation.privileged", None),
    "stage": ("observation.stage", None),
    "success": ("observation.success", None),
}
INSTRUCTION_KEY = "observation.instruction"  # token ids [16] (docs/interfaces.md), the same on every frame
IMAGE_KEYS = {cam: f"observation.images.{cam}" for cam in CAMERAS}
CODECS = {  # name -> (encoder, pix_fmt, options, lossless)
    "lossless": ("libx264rgb", "rgb24", {"qp": "0"}, True),
    "h264": ("libx264", "yuv444p", {"qp": "0"}, False),
    "av1": ("libsvtav1", "yuv420p", {}, False),
    "h264_420": ("libx264", "yuv420p", {"crf": "18"}, False),
}


def _need(module: str):
    try:
        return __import__(module)
    except ImportError as e:
        raise ImportError(f"envs_mjx.lerobot needs {module}: pip install 'atvla-jax[lerobot]' ({e})") from e


# ---- parquet columns ---------------------------------------------------------------------------------

def _column(x: np.ndarray):
    """[T, *shape] -> an arrow column of T nested fixed-size lists (a scalar column when shape is ())."""
    pa = _need("pyarrow")
    arr = pa.array(np.ascontiguousarray(x).reshape(-1))
    for d in reversed(x.shape[1:]):
        arr = pa.FixedSizeListArray.from_arrays(arr, d)
    return arr


def _from_column(col, shape, dtype) -> np.ndarray:
    pa = _need("pyarrow")
    a = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    while pa.types.is_fixed_size_list(a.type) or pa.types.is_list(a.type) or pa.types.is_large_list(a.type):
        a = a.flatten()
    return a.to_numpy(zero_copy_only=False).astype(dtype).reshape(-1, *shape)


# ---- videos ------------------------------------------------------------------------------------------

def write_video(path: str, frames: np.ndarray, fps: int, codec: str = "lossless") -> None:
    """`frames` [T, H, W, 3] uint8 -> an MP4 file."""
    av = _need("av")
    encoder, pix_fmt, options, _ = CODECS[codec]
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with av.open(path, "w") as container:
        stream = container.add_stream(encoder, rate=fps)
        stream.height, stream.width = frames.shape[1:3]
        stream.pix_fmt, stream.options = pix_fmt, dict(options)
        for f in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")))
        container.mux(stream.encode())


def read_video(path: str) -> np.ndarray:
    """An MP4 file -> its frames [T, H, W, 3] uint8 (RGB)."""
    av = _need("av")
    with av.open(path) as container:
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])


# ---- export ------------------------------------------------------------------------------------------

def _stats(x: np.ndarray, image: bool = False) -> dict:
    x = x.astype(np.float64)
    if image:  # LeRobot's convention: per channel over frames and pixels, in [0, 1], shape [3, 1, 1]
        x = x.reshape(-1, x.shape[-1]) / 255.0
        f = lambda v: v.reshape(-1, 1, 1).tolist()  # noqa: E731
    else:
        x = x if x.ndim > 1 else x[:, None]  # stats keep the feature's shape ([1] for a scalar)
        f = lambda v: v.tolist()  # noqa: E731
    return {"min": f(x.min(0)), "max": f(x.max(0)), "mean": f(x.mean(0)), "std": f(x.std(0)), "count": [len(x)]}


def _instruction_text(tokens: np.ndarray, manifest: dict, task: str) -> str:
    tok = manifest.get("tokenizer") or {}
    if tok.get("kind") == "word+byte":
        from envs_mjx.language import Tokenizer
        return Tokenizer.from_dict(tok).decode(tokens[tokens > 2])  # without pad, bos, eos
    return f"{task}: tokens {' '.join(str(int(t)) for t in tokens if t)}"


def _features(frame_fields: dict, instruction_len: int, fps: int, codec: str) -> dict:
    """info.json's features from `frame_fields` {name: (per-frame shape, dtype)} of the shards."""
    out = {}
    if "images" in frame_fields:
        encoder, pix_fmt, _, _ = CODECS[codec]
        h, w = frame_fields["images"][0][1:3]
        for cam, key in IMAGE_KEYS.items():
            out[key] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                        "info": {"video.fps": float(fps), "video.height": h, "video.width": w,
                                 "video.channels": 3, "video.codec": "av1" if codec == "av1" else "h264",
                                 "video.pix_fmt": pix_fmt, "video.is_depth_map": False, "has_audio": False,
                                 "atvla.encoder": encoder, "atvla.camera": cam}}
    for name, (key, names) in FRAME_FEATURES.items():
        if name in frame_fields:
            shape, dtype = frame_fields[name]
            out[key] = {"dtype": dtype, "shape": list(shape) or [1], "names": names}
    out[INSTRUCTION_KEY] = {"dtype": "int32", "shape": [instruction_len], "names": None}
    for key, dtype in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                       ("index", "int64"), ("task_index", "int64"), ("next.done", "bool")):
        out[key] = {"dtype": dtype, "shape": [1], "names": None}
    return out


def export(demos: str, out: str, codec: str = "lossless") -> dict:
    """Write the shards of `demos` (docs/interfaces.md) as a LeRobot v2.1 dataset in `out`; returns info.json."""
    pa, pq = _need("pyarrow"), __import__("pyarrow.parquet").parquet
    if codec not in CODECS:
        raise ValueError(f"codec {codec!r}: expected one of {sorted(CODECS)}")
    with open(os.path.join(demos, "manifest.json")) as f:
        manifest = json.load(f)
    fps = int(round(1.0 / manifest.get("control_dt", 0.04)))
    frame_fields, instruction_len = {}, 0
    os.makedirs(os.path.join(out, "meta"), exist_ok=True)
    tasks, episodes, stats_lines = {}, [], []
    index = 0
    for shard in manifest["shards"]:
        with np.load(os.path.join(demos, shard["file"])) as z:
            arrays = {k: z[k] for k in z.files}
        n, horizon = arrays["action"].shape[:2]
        lengths = arrays.get("length", np.full(n, horizon, np.int32))
        for name in ("images", *FRAME_FEATURES):
            if name in arrays:
                frame_fields.setdefault(name, (arrays[name].shape[2:], str(arrays[name].dtype)))
        instruction_len = arrays["instruction"].shape[1]
        for i in range(n):
            ep, length = len(episodes), int(lengths[i])
            chunk = ep // CHUNKS_SIZE
            text = _instruction_text(arrays["instruction"][i], manifest, shard["task"])
            task_index = tasks.setdefault(text, len(tasks))
            frames = {name: arrays[name][i, :length] for name in FRAME_FEATURES if name in arrays}
            columns = {FRAME_FEATURES[name][0]: _column(x) for name, x in frames.items()}
            columns[INSTRUCTION_KEY] = _column(np.repeat(arrays["instruction"][i][None], length, 0))
            t = np.arange(length)
            columns.update({
                "timestamp": pa.array((t / fps).astype(np.float32)), "frame_index": pa.array(t.astype(np.int64)),
                "episode_index": pa.array(np.full(length, ep, np.int64)),
                "index": pa.array((index + t).astype(np.int64)),
                "task_index": pa.array(np.full(length, task_index, np.int64)), "next.done": pa.array(t == length - 1)})
            path = os.path.join(out, DATA_PATH.format(episode_chunk=chunk, episode_index=ep))
            os.makedirs(os.path.dirname(path), exist_ok=True)
            pq.write_table(pa.table(columns), path)
            stats = {FRAME_FEATURES[name][0]: _stats(x) for name, x in frames.items()}
            if "images" in arrays:
                for c, (cam, key) in enumerate(IMAGE_KEYS.items()):
                    video = arrays["images"][i, :length, c]
                    write_video(os.path.join(out, VIDEO_PATH.format(episode_chunk=chunk, video_key=key,
                                                                    episode_index=ep)), video, fps, codec)
                    stats[key] = _stats(video, image=True)
            stats_lines.append({"episode_index": ep, "stats": stats})
            episodes.append({"episode_index": ep, "tasks": [text], "length": length, "atvla_task": shard["task"],
                             "atvla_task_id": int(arrays["task_id"][i])})
            index += length
    n_cams = len(CAMERAS) if "images" in frame_fields else 0
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": "atvla_sim_dual_gripper",
            "total_episodes": len(episodes), "total_frames": index, "total_tasks": len(tasks),
            "total_videos": len(episodes) * n_cams, "total_chunks": (len(episodes) - 1) // CHUNKS_SIZE + 1,
            "chunks_size": CHUNKS_SIZE, "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
            "data_path": DATA_PATH, "video_path": VIDEO_PATH if n_cams else None,
            "features": _features(frame_fields, instruction_len, fps, codec)}
    _write_json(os.path.join(out, "meta", "info.json"), info)
    _write_jsonl(os.path.join(out, "meta", "episodes.jsonl"), episodes)
    _write_jsonl(os.path.join(out, "meta", "tasks.jsonl"), [{"task_index": i, "task": t} for t, i in tasks.items()])
    _write_jsonl(os.path.join(out, "meta", "episodes_stats.jsonl"), stats_lines)
    _write_json(os.path.join(out, "meta", "atvla.json"),
                {"format": 1, "codec": codec, "lossless_video": CODECS[codec][3],
                 "manifest": {k: v for k, v in manifest.items() if k != "shards"}})
    return info


def _write_json(path, obj):
    with open(path, "w") as f:
        json.dump(obj, f, indent=1)


def _write_jsonl(path, rows):
    with open(path, "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in rows)


def _read_jsonl(path) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


# ---- import ------------------------------------------------------------------------------------------

def import_dataset(dataset: str, out: str) -> dict:
    """Read a LeRobot v2.x dataset with our feature keys (what `export` writes) back into shards in `out`
    (`out/manifest.json`, `out/<task>_0.npz`), which `train` reads with `--demos out`; returns the manifest.

    Needs observation.state, action and observation.contact; the instruction tokens come from the
    observation.instruction column, else from the task text through our tokenizer; the task from
    episodes.jsonl's atvla_task (else "lerobot")."""
    pq = __import__("pyarrow.parquet").parquet
    _need("pyarrow")
    info = json.load(open(os.path.join(dataset, "meta", "info.json")))
    episodes = _read_jsonl(os.path.join(dataset, "meta", "episodes.jsonl"))
    extra_path = os.path.join(dataset, "meta", "atvla.json")
    extra = json.load(open(extra_path)) if os.path.exists(extra_path) else {}
    base = dict(extra.get("manifest", {}))
    features = info["features"]
    missing = [k for k in ("observation.state", "action", "observation.contact") if k not in features]
    if missing:
        raise ValueError(f"{dataset}: no feature {missing} (our layout: docs/interfaces.md, envs_mjx/lerobot.py)")
    dtypes = {name: (base.get("fields", {}).get(name, {}).get("dtype") or features[key]["dtype"])
              for name, (key, _) in FRAME_FEATURES.items() if key in features}
    tokenizer = None
    by_task: dict[str, list[dict]] = {}
    for e in episodes:
        ep, chunk = e["episode_index"], e["episode_index"] // info.get("chunks_size", CHUNKS_SIZE)
        table = pq.read_table(os.path.join(dataset, info["data_path"].format(episode_chunk=chunk, episode_index=ep)))
        length = table.num_rows
        arrays = {}
        for name, dtype in dtypes.items():
            key = FRAME_FEATURES[name][0]
            shape = [] if features[key]["shape"] == [1] else features[key]["shape"]
            arrays[name] = _from_column(table.column(key), shape, dtype)
        if INSTRUCTION_KEY in table.column_names:
            arrays["instruction"] = _from_column(table.column(INSTRUCTION_KEY), features[INSTRUCTION_KEY]["shape"],
                                                 np.int32)[0]
        else:
            if tokenizer is None:
                from envs_mjx.language import Tokenizer, tokenizer as default_tokenizer
                tok = base.get("tokenizer") or {}
                tokenizer = Tokenizer.from_dict(tok) if tok.get("kind") == "word+byte" else default_tokenizer()
            arrays["instruction"] = tokenizer.encode(e["tasks"][0])
        if all(k in features for k in IMAGE_KEYS.values()):
            videos = [read_video(os.path.join(dataset, info["video_path"].format(
                episode_chunk=chunk, video_key=key, episode_index=ep))) for key in IMAGE_KEYS.values()]
            if any(v.shape[0] != length for v in videos):
                raise ValueError(f"{dataset}: episode {ep} has {length} frames but videos of "
                                 f"{[v.shape[0] for v in videos]}")
            arrays["images"] = np.stack(videos, 1)  # [T, 3, H, W, 3]
        task = e.get("atvla_task", "lerobot")
        arrays["task_id"] = np.int32(e.get("atvla_task_id", base.get("task_ids", {}).get(task, 0)))
        arrays["length"] = np.int32(length)
        by_task.setdefault(task, []).append(arrays)
    os.makedirs(out, exist_ok=True)
    shards, fields = [], {}
    for task, eps in by_task.items():
        horizon = max(int(a["length"]) for a in eps)
        stacked = {}
        for k in eps[0]:
            if np.ndim(eps[0][k]) and k not in ("instruction",):  # per frame: pad with the last frame
                stacked[k] = np.stack([np.concatenate([a[k], np.repeat(a[k][-1:], horizon - len(a[k]), 0)])
                                       for a in eps])
            else:
                stacked[k] = np.stack([np.asarray(a[k]) for a in eps])
        file = f"{task}_0.npz"
        np.savez(os.path.join(out, file), **stacked)
        shards.append({"file": file, "task": task, "episodes": len(eps), "nonfinite_episodes": _nonfinite(stacked)})
        lead = {k: 2 if k not in ("instruction", "task_id", "length") else 1 for k in stacked}
        fields.update({k: {"shape": list(v.shape[lead[k]:]), "dtype": str(v.dtype)} for k, v in stacked.items()
                       if k != "length"})
    manifest = {**base, "tasks": list(by_task) if not base.get("tasks") else [t for t in base["tasks"] if t in by_task],
                "episodes": base.get("episodes", max(len(v) for v in by_task.values())),
                "horizon": base.get("horizon", max(int(a["length"]) for v in by_task.values() for a in v)),
                "control_dt": base.get("control_dt", 1.0 / info["fps"]),
                "fields": base.get("fields") or fields,  # the source's own description when exported by us
                "tokenizer": base.get("tokenizer") or (tokenizer.to_dict() if tokenizer else None),
                "shards": shards, "source": {"lerobot": os.path.normpath(dataset), "codec": extra.get("codec")}}
    _write_json(os.path.join(out, "manifest.json"), manifest)
    return manifest


def _nonfinite(arrays: dict) -> list[int]:
    n = arrays["task_id"].shape[0]
    ok = np.ones(n, bool)
    for v in arrays.values():
        if np.issubdtype(v.dtype, np.floating) and v.ndim >= 2:
            ok &= np.isfinite(v.reshape(n, -1)).all(1)
    return np.flatnonzero(~ok).tolist()


# ---- CLI ---------------------------------------------------------------------------------------------

def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m envs_mjx.lerobot", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    e = sub.add_parser("export", help="demo shards -> a LeRobot v2.1 dataset")
    e.add_argument("--demos", required=True, help="folder with manifest.json (envs_mjx.generate --out)")
    e.add_argument("--out", required=True, help="dataset folder to write")
    e.add_argument("--codec", default="lossless", choices=sorted(CODECS), help="camera videos (default: %(default)s)")
    i = sub.add_parser("import", help="a LeRobot dataset with our features -> demo shards")
    i.add_argument("--dataset", required=True)
    i.add_argument("--out", required=True, help="shard folder to write (train: --demos OUT)")
    a = p.parse_args(argv)
    if a.command == "export":
        info = export(a.demos, a.out, a.codec)
        print(f"[lerobot] {a.demos} -> {a.out}: {info['total_episodes']} episodes, {info['total_frames']} frames, "
              f"{info['total_videos']} videos ({a.codec}), {info['total_tasks']} instructions")
    else:
        m = import_dataset(a.dataset, a.out)
        print(f"[lerobot] {a.dataset} -> {a.out}: {sum(s['episodes'] for s in m['shards'])} episodes of "
              f"{', '.join(m['tasks'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
