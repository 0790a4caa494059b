"""Episode videos: a frame shows the three cameras, the pad forces, contact, gate and sub-stages with a cursor
at its step; MP4 when PyAV is there, GIF otherwise; `--video N` reaches the evaluation."""
import pathlib

import numpy as np

from train import video

ROOT = pathlib.Path(__file__).resolve().parents[1]


def records(T=30, seed=0):
    rng = np.random.default_rng(seed)
    return {"images": rng.random((T, 3, 32, 32, 3)).astype(np.float32),
            "force6d": np.abs(rng.normal(0, 1, (T, 4, 6))).astype(np.float32),
            "contact": (np.arange(T) >= T // 2).astype(np.float32),
            "gate_prob": np.linspace(0, 1, T).astype(np.float32), "gate_on": np.arange(T) > T // 2,
            "stage": np.minimum(np.arange(T) // 10, 2).astype(np.int32)}


def test_a_frame_holds_the_cameras_upsampled_and_a_moving_cursor():
    rec = records()
    frames = video.episode_frames(rec, ["grasp", "place"], "pick_place - test")
    cam_h = 32 * video.SCALE
    assert frames.shape == (30, video.HEADER_HEIGHT + cam_h + video.CHART_HEIGHT, 3 * cam_h, 3)
    assert frames.dtype == np.uint8
    top = frames[3, video.HEADER_HEIGHT:video.HEADER_HEIGHT + cam_h]
    want = np.clip(rec["images"][3] * 255, 0, 255).astype(np.uint8)  # [3, 32, 32, 3]
    np.testing.assert_array_equal(top[::video.SCALE, :: video.SCALE], want.transpose(1, 0, 2, 3).reshape(32, 96, 3))
    red = lambda f: np.flatnonzero(((f[..., 0] > 200) & (f[..., 1] < 60)).sum(0) > video.CHART_HEIGHT // 2)  # noqa
    chart = frames[:, -video.CHART_HEIGHT:]
    assert red(chart[5]).mean() < red(chart[25]).mean()  # the cursor moves right with the step
    assert not np.array_equal(frames[0, :video.HEADER_HEIGHT], frames[-1, :video.HEADER_HEIGHT])  # query, stages


def test_videos_are_written_as_mp4_or_gif(tmp_path, monkeypatch):
    frames = video.episode_frames(records(T=12), ["grasp", "place"])
    path = video.write_video(str(tmp_path / "ep.mp4"), frames)
    try:
        import av  # noqa: F401
        from envs_mjx.lerobot import read_video
        assert path.endswith(".mp4") and read_video(path).shape == frames.shape
    except ImportError:
        assert path.endswith(".gif")
    gif = video.write_video(str(tmp_path / "ep.gif"), frames)
    from PIL import Image
    with Image.open(gif) as im:
        assert im.n_frames == 12 and im.size == (frames.shape[2], frames.shape[1])


def test_the_eval_cli_takes_video():
    from train.main import parse_args
    shipped = ["eval", "--models", str(ROOT / "checkpoints" / "vanilla_sim_small")]
    assert parse_args([*shipped, "--video", "2"]).video == 2
    assert parse_args(shipped).video == 0


def test_a_scripted_episode_has_no_gate_and_renders_to_a_file(tmp_path):
    """The oracle's records (envs_mjx.rollout.record_frame: uint8 images, no gate) draw with the same frames;
    the gate row reads n/a and the header has one look per stage count."""
    from envs_mjx import episode_video
    rec = records(T=12)
    rec["images"] = np.round(rec["images"] * 255).astype(np.uint8)
    del rec["gate_prob"], rec["gate_on"]
    assert not episode_video.has_gate(rec)
    frames = episode_video.episode_frames(rec, ["grasp", "place"], "pick_place - scripted")
    cam_h = 32 * video.SCALE
    assert frames.shape == (12, video.HEADER_HEIGHT + cam_h + video.CHART_HEIGHT, 3 * cam_h, 3)
    top = frames[3, video.HEADER_HEIGHT:video.HEADER_HEIGHT + cam_h]
    np.testing.assert_array_equal(top[::video.SCALE, ::video.SCALE], rec["images"][3].transpose(1, 0, 2, 3).reshape(32, 96, 3))
    reached = np.array([True, False])
    path = episode_video.write_episode(str(tmp_path), "pick_place", "scripted touch", 0, rec, reached, ["grasp", "place"])
    assert path.rsplit("/", 1)[1].split(".")[0] == "pick_place_scripted_touch_ep0_failure"
    assert (tmp_path / path.rsplit("/", 1)[1]).stat().st_size > 1000


def test_the_drawing_is_in_envs_mjx_which_never_imports_train():
    import re
    pattern = re.compile(r"^\s*(import|from)\s+(train|atvla_jax)\b", re.M)
    hits = [p.name for p in (ROOT / "envs_mjx").rglob("*.py") if pattern.search(p.read_text())]
    assert not hits, f"envs_mjx imports train or atvla_jax in {hits}"
