"""Episode video frames: the cameras, beside the touch, the gate (when there is one) and the sub-stages.

Shared by the policy videos (`train/video.py`, `python -m train.main eval ... --video N`) and the
scripted-oracle videos (`python -m envs_mjx.demo_check ... --video K`). Each frame: on the left, when given, a
third-person view (envs_mjx/third_person.py) under its caption; on the right the three camera views (head, left
wrist, right wrist) upsampled 4x and under them a chart of the whole episode with a cursor at the current step: the
normal force of each of the four pads, the contact label, the gate's probability with the steps where the tactile
token was the query shaded, and the sub-stage timeline (legends right of the plots); a header names the active
query and the sub-stages reached. A record without `gate_prob` / `gate_on` (a scripted episode has no gate)
draws the gate as "n/a". MP4 (H.264 through PyAV, the `lerobot` extra; yuv420p, which every player shows) or,
without PyAV, an animated GIF (Pillow, which matplotlib brings); `python -m envs_mjx.episode_video IN.mp4 OUT.gif`
makes a small GIF of a video (docs/). Numpy and matplotlib only (importing the `envs_mjx` package still loads JAX
and MuJoCo).
"""
from __future__ import annotations

import os
import re

import numpy as np

SCALE = 4  # camera upsampling (32 px -> 128 px)
CHART_HEIGHT = 288
HEADER_HEIGHT = 24
CAMERAS = ("head", "left wrist", "right wrist")
PAD_NAMES = ("left a", "left b", "right a", "right b")


def has_gate(rec: dict) -> bool:
  """Whether an episode record carries a gate (a policy's) or not (the scripted oracle's)."""
  return "gate_prob" in rec and "gate_on" in rec


def _pyplot():
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  return plt


def _chart(rec: dict, stage_names, title: str, width: int):
  """The whole-episode chart as an RGB array [CHART_HEIGHT, W, 3] and the pixel column of each step."""
  plt = _pyplot()
  t = np.arange(len(rec["contact"]))
  fig, axes = plt.subplots(3, 1, figsize=(width / 96, CHART_HEIGHT / 96), dpi=96, sharex=True,
                           gridspec_kw={"height_ratios": [2, 1.4, 1]})
  force_n = np.linalg.norm(np.asarray(rec["force6d"])[..., :3], axis=-1)  # [T, 4] normal force per pad, N
  for p in range(force_n.shape[1]):
    axes[0].plot(t, force_n[:, p], lw=1, label=PAD_NAMES[p])
  axes[0].set_ylabel("pad N", fontsize=7)
  legend = {"fontsize": 5, "loc": "upper left", "bbox_to_anchor": (1.01, 1.0), "frameon": False, "borderaxespad": 0,
            "handlelength": 1.2}  # outside the axes: inside, the lines ran through it (a 20 N grip, contact = 1)
  axes[0].legend(**legend)
  axes[0].set_title(title, fontsize=7)
  if has_gate(rec):
    gate_on = np.asarray(rec["gate_on"]).astype(bool)
    axes[1].fill_between(t, 0, 1, where=gate_on, step="mid", color="tab:orange", alpha=0.25, lw=0,
                         label="tactile query")
  axes[1].step(t, rec["contact"], where="mid", color="k", lw=1, label="contact label")
  if has_gate(rec):
    axes[1].plot(t, rec["gate_prob"], color="tab:red", lw=1, label="gate p")
  else:
    axes[1].plot([], [], color="tab:red", lw=1, label="gate p:\nn/a (no gate)")
  axes[1].set_ylim(-0.05, 1.05)
  axes[1].legend(**legend)
  n = len(stage_names)
  axes[2].fill_between(t, 0, rec["stage"], step="mid", color="tab:green", alpha=0.5, lw=0)
  axes[2].set_ylim(0, max(n, 1))
  axes[2].set_yticks(np.arange(n) + 0.5, list(stage_names), fontsize=5)
  axes[2].set_xlabel("control step (25 Hz)", fontsize=6)
  for ax in axes:
    ax.tick_params(labelsize=5)
    ax.set_xlim(0, max(len(t) - 1, 1))
  fig.subplots_adjust(left=0.12, right=0.80, top=0.93, bottom=0.12, hspace=0.15)
  fig.canvas.draw()
  image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
  # pixel columns of the steps (display coords have their origin bottom-left; x is what we need)
  cols = axes[2].transData.transform(np.stack([t, np.zeros_like(t)], 1))[:, 0]
  scale = image.shape[1] / fig.bbox.width
  plt.close(fig)
  return image, np.clip(np.round(cols * scale).astype(int), 0, image.shape[1] - 1)


def _text_strip(text: str, width: int, color="k") -> np.ndarray:
  """One line of text as an RGB strip [~HEADER_HEIGHT, ~width, 3] (matplotlib may round a pixel either way)."""
  plt = _pyplot()
  fig = plt.figure(figsize=(width / 96, HEADER_HEIGHT / 96), dpi=96)
  fig.text(0.01, 0.5, text, fontsize=7, va="center", color=color)
  fig.canvas.draw()
  image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
  plt.close(fig)
  return image


def _headers(stage_names, width: int, gate: bool) -> dict:
  """{(tactile query? or None without a gate, stages reached): RGB strip [HEADER_HEIGHT, width, 3]}."""
  out = {}
  for query in ((False, True) if gate else (None,)):
    for k in range(len(stage_names) + 1):
      done = ", ".join(stage_names[:k]) or "none"
      what = {None: "n/a (scripted oracle)", False: "state token", True: "TACTILE token"}[query]
      out[query, k] = _text_strip(f"query: {what}   sub-stages {k}/{len(stage_names)}: {done}", width,
                                  "tab:orange" if query else "k")
  return out


def _fit(image: np.ndarray, height: int, width: int) -> np.ndarray:
  """Crop or pad (white) an RGB array to [height, width, 3] (matplotlib may round a pixel either way)."""
  out = np.full((height, width, 3), 255, np.uint8)
  h, w = min(height, image.shape[0]), min(width, image.shape[1])
  out[:h, :w] = image[:h, :w]
  return out


def camera_bytes(images) -> np.ndarray:
  """Camera images [T, 3, H, W, 3], floats in [0, 1] or uint8 (as shards store them) -> uint8."""
  images = np.asarray(images)
  if images.dtype == np.uint8:
    return images
  return np.clip(np.nan_to_num(images * 255.0), 0, 255).astype(np.uint8)  # NaN (a blown-up sim): black


def third_person_size(image_size: int) -> int:
  """Pixels per side of the third-person render for cameras of `image_size`: half the height it fills beside them
  (the upsampled cameras and the chart), so it is shown upsampled 2x (208 px for 32 px cameras)."""
  return (image_size * SCALE + CHART_HEIGHT) // 2


def _panel(view: np.ndarray, height: int) -> np.ndarray:
  """Third-person frames [T, h, w, 3] uint8 -> [T, height, width, 3], nearest-neighbour, width even (for yuv420)."""
  T, h, w, _ = view.shape
  width = 2 * max(1, round(w * height / h / 2))
  rows = np.arange(height) * h // height
  cols = np.arange(width) * w // width
  return view[:, rows][:, :, cols]


def first_nonfinite(rec: dict) -> int | None:
  """The first step whose force, qpos or (float) images hold a NaN / inf (the physics blew up), or None."""
  bad = None
  for key in ("force6d", "qpos", "images"):
    x = np.asarray(rec[key]) if key in rec else None
    if x is not None and x.dtype.kind == "f":
      bad = (bad if bad is not None else False) | ~np.isfinite(x.reshape(x.shape[0], -1)).all(1)
  return None if bad is None or not bad.any() else int(np.argmax(bad))


def episode_frames(rec: dict, stage_names, title: str = "", view=None, view_label: str = "third person") -> np.ndarray:
  """One episode's records {images [T, 3, H, W, 3] in [0, 1] or uint8, force6d [T, 4, 6], contact [T],
  stage [T], and, for a policy, gate_prob [T], gate_on [T]} -> frames [T, HEADER + H SCALE + CHART, 3 W SCALE, 3]
  uint8. `view` [T, h, w, 3] (a third-person render, envs_mjx/third_person.py; uint8 or floats in [0, 1]): a panel
  left of all that, `view_label` above it, scaled to the height of the cameras and the chart (the frame widens by
  the panel's width)."""
  blown = first_nonfinite(rec)
  if blown is not None:  # the panels turn black from there: say why
    title = f"{title} - sim NaN from step {blown}"
  images = camera_bytes(rec["images"])  # [T, 3, H, W, 3]
  T, n_cam, h, w, _ = images.shape
  cams = images.repeat(SCALE, 2).repeat(SCALE, 3)  # [T, 3, sH, sW, 3]
  cams = cams.transpose(0, 2, 1, 3, 4).reshape(T, h * SCALE, n_cam * w * SCALE, 3)
  width = cams.shape[2]
  gate = has_gate(rec)
  chart, cols = _chart(rec, stage_names, title, width)
  chart = _fit(chart, CHART_HEIGHT, width)
  headers = {k: _fit(v, HEADER_HEIGHT, width) for k, v in _headers(stage_names, width, gate).items()}
  n = len(stage_names)
  height = HEADER_HEIGHT + cams.shape[1] + CHART_HEIGHT
  panel = None
  if view is not None:
    view = camera_bytes(view)
    if view.ndim != 4 or view.shape[0] != T or view.shape[-1] != 3:
      raise ValueError(f"view: expected [{T}, h, w, 3] (one frame per step), got {list(view.shape)}")
    panel = _panel(view, height - HEADER_HEIGHT)
    caption = _fit(_text_strip(view_label, panel.shape[2]), HEADER_HEIGHT, panel.shape[2])
  left = 0 if panel is None else panel.shape[2]
  frames = np.empty((T, height, left + width, 3), np.uint8)
  for i in range(T):
    if panel is not None:
      frames[i, :HEADER_HEIGHT, :left] = caption
      frames[i, HEADER_HEIGHT:, :left] = panel[i]
    query = bool(rec["gate_on"][i]) if gate else None
    frames[i, :HEADER_HEIGHT, left:] = headers[query, min(max(int(rec["stage"][i]), 0), n)]
    frames[i, HEADER_HEIGHT:HEADER_HEIGHT + cams.shape[1], left:] = cams[i]
    c = chart.copy()
    c[:, max(cols[i] - 1, 0):cols[i] + 1] = (220, 30, 30)  # the cursor
    frames[i, HEADER_HEIGHT + cams.shape[1]:, left:] = c
  return frames


def write_video(path: str, frames: np.ndarray, fps: int = 25) -> str:
  """`frames` [T, H, W, 3] uint8 -> `path` as MP4 (PyAV) or, without PyAV, `path` with .gif; returns the file."""
  try:
    import av  # noqa: F401
  except ImportError:
    av = None
  os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
  if av is not None and path.endswith(".mp4"):
    from envs_mjx.lerobot import write_video as write_mp4
    write_mp4(path, frames, fps, codec="h264_420")
    return path
  return write_gif(os.path.splitext(path)[0] + ".gif", frames, fps)


def write_gif(path: str, frames: np.ndarray, fps: int = 25, every: int = 1, colors: int = 256) -> str:
  """`frames` [T, H, W, 3] uint8 -> an animated GIF at `path` (Pillow) of every `every`-th frame, in real time
  (each shown `every` / `fps` s), with a palette of `colors` (fewer: a smaller file); returns `path`."""
  from PIL import Image
  os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
  frames = np.asarray(frames)[::every]
  pictures = [Image.fromarray(f) for f in frames]
  if colors < 256:  # one palette for the whole clip (from 8 frames spread over it), so colours do not flicker;
    # octree keeps the few pixels of the thin coloured curves that median cut merges into grey
    sample = frames[np.linspace(0, len(frames) - 1, min(8, len(frames))).astype(int)]
    palette = Image.fromarray(np.concatenate(list(sample), 0)).quantize(colors, method=Image.Quantize.FASTOCTREE)
    pictures = [p.quantize(palette=palette, dither=Image.Dither.NONE) for p in pictures]
  pictures[0].save(path, save_all=True, append_images=pictures[1:], duration=int(1000 * every / fps), loop=0)
  return path


def write_episode(out: str, task: str, label: str, index: int, rec: dict, reached, stage_names, view=None,
                  view_label: str = "third person") -> str:
  """Draw one episode (`rec`, `view`, `view_label` as for `episode_frames`, `reached` [n_stages] bools) and write it
  under `out` as <task>_<label>_ep<index>_<success|failure>.mp4 (or .gif); returns the file."""
  reached = np.asarray(reached, bool)
  ok = bool(reached.all())
  outcome = "success" if ok else "failure"
  title = f"{task} - {label} - episode {index} - {outcome} ({int(reached.sum())}/{reached.shape[0]} stages)"
  frames = episode_frames(rec, list(stage_names), title, view, view_label)
  safe = re.sub(r"[^A-Za-z0-9-]+", "_", label).strip("_")
  return write_video(os.path.join(out, f"{task}_{safe}_ep{index}_{outcome}.mp4"), frames)


def main(argv=None) -> int:
  """`python -m envs_mjx.episode_video IN.mp4 OUT.gif [--every 2] [--colors 128]`: a small GIF of a video (docs/)."""
  import argparse
  p = argparse.ArgumentParser(prog="python -m envs_mjx.episode_video", description=main.__doc__)
  p.add_argument("video", help="an episode video (.mp4, read with PyAV)")
  p.add_argument("gif", help="the GIF to write")
  p.add_argument("--every", type=int, default=2, help="keep every N-th frame (default: %(default)s)")
  p.add_argument("--colors", type=int, default=128, help="palette size, 2..256 (default: %(default)s)")
  p.add_argument("--fps", type=int, default=25, help="frames per second of the video (default: %(default)s)")
  a = p.parse_args(argv)
  if a.every < 1 or not 2 <= a.colors <= 256 or a.fps < 1:
    p.error("expected --every >= 1, --colors in 2..256, --fps >= 1")
  from envs_mjx.lerobot import read_video
  path = write_gif(a.gif, read_video(a.video), a.fps, a.every, a.colors)
  print(f"wrote {path} ({os.path.getsize(path) / 1e6:.2f} MB)")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
