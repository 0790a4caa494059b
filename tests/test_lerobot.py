"""Demo shards -> LeRobot v2.1 dataset -> shards: the same arrays (camera frames bit-exact with the lossless
codec, within codec tolerance otherwise), a layout LeRobot's readers expect, and `train` reads the result."""
import json
import os

import numpy as np
import pytest

pytest.importorskip("pyarrow")
pytest.importorskip("av")

from envs_mjx import language, lerobot  # noqa: E402
from train.dataset import DemoDataset  # noqa: E402
from train.synthetic import write_synthetic_shards  # noqa: E402


def shards(root):
    m = json.load(open(os.path.join(root, "manifest.json")))
    out = {}
    for s in m["shards"]:
        with np.load(os.path.join(root, s["file"])) as z:
            out[s["task"]] = {k: z[k] for k in z.files}
    return m, out


def valid_frames(x, length):
    return [x[i, :n] for i, n in enumerate(length)]


def test_export_then_import_gives_the_same_arrays_and_train_reads_them(tmp_path):
    demos = write_synthetic_shards(str(tmp_path / "demos"), episodes=2, horizon=8, lengths=[8, 5])
    info = lerobot.export(demos, str(tmp_path / "ds"))
    manifest = lerobot.import_dataset(str(tmp_path / "ds"), str(tmp_path / "back"))
    m0, a = shards(demos)
    m1, b = shards(str(tmp_path / "back"))
    assert manifest == m1 and m1["tasks"] == m0["tasks"]
    assert {k: v for k, v in m1.items() if k not in ("shards", "source")} == {k: v for k, v in m0.items() if k != "shards"}
    for task in m0["tasks"]:
        assert sorted(a[task]) == sorted(b[task])
        length = a[task]["length"]
        for k, x in a[task].items():
            y = b[task][k]
            assert x.dtype == y.dtype, k
            if x.ndim >= 2 and k != "instruction":  # per frame: frames past an episode's end are padding
                for u, v in zip(valid_frames(x, length), valid_frames(y, length)):
                    np.testing.assert_array_equal(u, v, err_msg=f"{task}/{k}")
            else:
                np.testing.assert_array_equal(x, y, err_msg=f"{task}/{k}")
    assert info["total_frames"] == 2 * (8 + 5) and info["total_videos"] == 4 * 3
    d0, d1 = DemoDataset(demos), DemoDataset(str(tmp_path / "back"))
    for u, v in zip(d0.stats, d1.stats):
        np.testing.assert_array_equal(u, v)
    rng = np.random.default_rng(0)
    batch = d1.sample(rng, 4, chunk=4, dual_stream=True)
    assert batch["slow"]["images"].shape == (4, 3, 32, 32, 3)


def test_the_layout_is_lerobot_v2_1_with_tactile_features(tmp_path):
    demos = write_synthetic_shards(str(tmp_path / "demos"), tasks=("stamp",), episodes=2, horizon=6)
    tok = language.tokenizer()
    m = json.load(open(os.path.join(demos, "manifest.json")))
    m["tokenizer"] = tok.to_dict()
    json.dump(m, open(os.path.join(demos, "manifest.json"), "w"))
    with np.load(os.path.join(demos, "stamp_0.npz")) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["instruction"] = np.stack([tok.encode("stamp inside the red square"), tok.encode("open the blue jar")])
    np.savez(os.path.join(demos, "stamp_0.npz"), **arrays)

    ds = tmp_path / "ds"
    info = lerobot.export(demos, str(ds))
    assert (info["codebase_version"], info["fps"], info["total_episodes"], info["total_tasks"]) == ("v2.1", 25, 2, 2)
    f = info["features"]
    assert f["observation.tactile.force6d"]["shape"] == [4, 6] and f["observation.tactile.marker2d"]["shape"] == [4, 63, 2]
    assert f["observation.tactile.vt_image"] == {"dtype": "uint8", "shape": [4, 16, 16, 3],
                                                 "names": ["pad", "height", "width", "channels"]}
    assert f["observation.contact"]["shape"] == [1] and f["observation.state"]["names"][6] == "left_grip"
    assert f["observation.images.head"]["dtype"] == "video" and f["observation.images.head"]["shape"] == [32, 32, 3]
    tasks = [json.loads(line) for line in open(ds / "meta" / "tasks.jsonl")]
    assert [t["task"] for t in tasks] == ["stamp inside the red square", "open the blue jar"]
    episodes = [json.loads(line) for line in open(ds / "meta" / "episodes.jsonl")]
    assert [e["length"] for e in episodes] == [6, 6] and episodes[1]["tasks"] == ["open the blue jar"]
    for e in episodes:
        assert (ds / info["data_path"].format(episode_chunk=0, episode_index=e["episode_index"])).exists()
        for key in lerobot.IMAGE_KEYS.values():
            assert (ds / info["video_path"].format(episode_chunk=0, video_key=key,
                                                   episode_index=e["episode_index"])).exists()
    stats = json.loads(open(ds / "meta" / "episodes_stats.jsonl").readline())["stats"]
    assert np.asarray(stats["observation.images.head"]["mean"]).shape == (3, 1, 1)
    assert np.asarray(stats["observation.tactile.force6d"]["max"]).shape == (4, 6)

    # a dataset without our token column gets its instructions from the task text, through our tokenizer
    import pyarrow.parquet as pq
    for e in episodes:
        path = ds / info["data_path"].format(episode_chunk=0, episode_index=e["episode_index"])
        pq.write_table(pq.read_table(path).drop_columns([lerobot.INSTRUCTION_KEY]), path)
    lerobot.import_dataset(str(ds), str(tmp_path / "back"))
    _, back = shards(str(tmp_path / "back"))
    np.testing.assert_array_equal(back["stamp"]["instruction"], arrays["instruction"])

    del info["features"]["observation.contact"]
    json.dump(info, open(ds / "meta" / "info.json", "w"))
    with pytest.raises(ValueError, match=r"no feature \['observation.contact'\]"):
        lerobot.import_dataset(str(ds), str(tmp_path / "back2"))


# av1 (LeRobot's default) halves chroma: on the synthetic shards' per-pixel noise it has no useful bound
@pytest.mark.parametrize("codec,tolerance", [("h264", 2), ("av1", None)])
def test_lossy_codecs_keep_frames_within_their_tolerance(tmp_path, codec, tolerance):
    demos = write_synthetic_shards(str(tmp_path / "demos"), tasks=("stamp",), episodes=1, horizon=6)
    lerobot.export(demos, str(tmp_path / "ds"), codec=codec)
    lerobot.import_dataset(str(tmp_path / "ds"), str(tmp_path / "back"))
    (_, a), (_, b) = shards(demos), shards(str(tmp_path / "back"))
    err = np.abs(a["stamp"]["images"].astype(int) - b["stamp"]["images"].astype(int))
    assert b["stamp"]["images"].shape == a["stamp"]["images"].shape
    assert tolerance is None or err.max() <= tolerance
    np.testing.assert_array_equal(a["stamp"]["force6d"], b["stamp"]["force6d"])  # parquet fields stay exact
