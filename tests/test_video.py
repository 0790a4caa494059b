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
    from envs_mjx.episode_video import write_gif
    small = write_gif(str(tmp_path / "small.gif"), frames, every=2, colors=32)  # what docs/ GIFs are made with
    with Image.open(small) as im:
        assert im.n_frames == 6 and im.info["duration"] == 80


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


def test_a_third_person_view_sits_left_of_the_cameras_at_their_height():
    """A view [T, h, w, 3] becomes a panel left of the header/cameras/chart column, scaled to the height under the
    header (2x for third_person_size), its caption above it; the column on the right is unchanged."""
    from envs_mjx import episode_video
    rec = records(T=6)
    size = episode_video.third_person_size(32)
    assert size == (32 * video.SCALE + video.CHART_HEIGHT) // 2
    view = np.random.default_rng(1).integers(0, 256, (6, size, size, 3), dtype=np.uint8)
    plain = video.episode_frames(rec, ["grasp", "place"], "t")
    frames = video.episode_frames(rec, ["grasp", "place"], "t", view, "third person (test)")
    panel_w = frames.shape[2] - plain.shape[2]
    assert frames.shape[:2] == plain.shape[:2] and panel_w == 2 * size and frames.shape[2] % 2 == 0
    np.testing.assert_array_equal(frames[:, :, panel_w:], plain)
    np.testing.assert_array_equal(frames[4, video.HEADER_HEIGHT::2, :panel_w:2], view[4])
    assert frames[0, :video.HEADER_HEIGHT, :panel_w].min() < 100  # the caption's text
    odd = video.episode_frames(rec, ["grasp", "place"], "t", view[:, :50, :70])  # any size: nearest, even width
    assert odd.shape[1] == plain.shape[1] and (odd.shape[2] - plain.shape[2]) % 2 == 0
    from envs_mjx.episode_video import first_nonfinite
    assert first_nonfinite(rec) is None
    rec["force6d"][4:] = np.nan  # a blown-up sim: the title says from when (the panels go black)
    assert first_nonfinite(rec) == 4 and video.episode_frames(rec, ["grasp"], "t", view).shape == frames.shape
    import pytest
    with pytest.raises(ValueError, match="one frame per step"):
        video.episode_frames(rec, ["grasp"], "t", view[:3])


def test_the_legends_sit_outside_the_plots():
    """The chart's legends are right of the axes (inside, a 20 N grip and a contact label of 1 ran through them):
    the columns right of the cursor's range hold the legend text and no curve."""
    from envs_mjx import episode_video
    rec = records(T=20)
    rec["force6d"][:] = 0
    rec["force6d"][:, :, 2] = 20.0  # a flat 20 N line at the top of the force plot
    chart, cols = episode_video._chart(rec, ["grasp", "place"], "t", 384)
    right = chart[:, cols.max() + 8:]
    assert right.shape[1] > 40 and (right < 128).any()  # text there
    colored = (right.max(-1).astype(int) - right.min(-1)) > 60  # a curve's colour (the text is grey/black)
    assert colored.sum() < 200 * 3  # only the legend handles (short coloured strokes)


def test_the_third_person_render_of_a_scene():
    """Our ray caster's third-person view of a real scene from qpos (any machine): shape, uint8, not constant,
    and the grippers' motion changes it. Small (32 px) to stay fast."""
    import jax
    import envs_mjx
    from envs_mjx import third_person
    env = envs_mjx.make("pick_place", render=False)
    view = third_person.ThirdPerson(env, size=32, backend="raycast")
    assert view.backend == "raycast" and "ray-cast" in view.label
    params = env.episode_params(jax.random.PRNGKey(0))
    q0 = np.asarray(env.mj_model.qpos0, np.float32)
    q1 = q0.copy()
    q1[env._pose_joints[2]] += 0.15  # the left gripper up 15 cm
    frames = view(params, np.stack([q0, q1]))
    assert frames.shape == (2, 32, 32, 3) and frames.dtype == np.uint8
    assert frames[0].std() > 5 and len(np.unique(frames[0].reshape(-1, 3), axis=0)) > 4
    assert not np.array_equal(frames[0], frames[1])
    import pytest
    with pytest.raises(ValueError, match="qpos"):
        view(params, q0)
    with pytest.raises(ValueError, match="backend"):
        third_person.ThirdPerson(env, 32, "opengl")


def test_mujocos_renderer_gives_the_same_kind_of_view_where_gl_exists():
    """With MUJOCO_GL=egl/osmesa/glfw and a working context, `auto` picks MuJoCo's renderer (skipped elsewhere)."""
    import os
    import pytest
    from envs_mjx import third_person
    if os.environ.get("MUJOCO_GL", "").lower() not in third_person.GL_BACKENDS:
        pytest.skip("MUJOCO_GL is not egl / osmesa / glfw")
    import jax
    import envs_mjx
    env = envs_mjx.make("pick_place", render=False)
    if not third_person._gl_works(env):
        pytest.skip("no GL context here")
    params = jax.vmap(env.episode_params)(jax.random.split(jax.random.PRNGKey(0), 1))
    qpos = np.asarray(env.mj_model.qpos0, np.float32)[None, None]  # [N 1, T 1, nq]
    views, caption = third_person.episode_views(env, params, qpos, 48)
    assert "MuJoCo" in caption and views[0].shape == (1, 48, 48, 3) and views[0].std() > 5
