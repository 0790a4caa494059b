"""The env API: make/reset/step contracts, errors, determinism, language, cameras."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from atvla_jax.config import TACTILE_FORMATS
from atvla_jax.config import get as model_config
from envs_mjx import language
from envs_mjx.env import HOME_ACTION

MODEL = model_config("sim_small", image_size=16)  # the model config the 16-pixel env feeds


@pytest.fixture(scope="module")
def env():
  return envs_mjx.make("pick_place", image_size=16)


@pytest.fixture(scope="module")
def fns(env):
  return jax.jit(env.reset), jax.jit(env.step)


@pytest.fixture(scope="module")
def first(env, fns):
  reset, step = fns
  s0 = reset(jax.random.PRNGKey(0))
  return s0, step(s0, jnp.asarray(HOME_ACTION))


def test_tasks_lists_the_registered_names():
  names = envs_mjx.tasks()
  assert {"stamp", "pick_place", "open_drawer"} <= set(names)


def test_unknown_task_lists_the_valid_ones():
  with pytest.raises(ValueError, match="valid tasks: .*stamp"):
    envs_mjx.make("no_such_task")


def test_unknown_option_is_rejected():
  with pytest.raises(TypeError, match="image_size"):
    envs_mjx.make("pick_place", imagesize=16)


def test_reset_and_step_have_the_documented_shapes_and_no_nan(first):
  for s in first:
    obs = s.obs
    assert obs["images"].shape == (3, 16, 16, 3) and obs["images"].dtype == jnp.float32
    assert obs["state"].shape == (14,)
    for fmt in TACTILE_FORMATS:  # the shapes the model reads (the pad and marker counts have one source each)
      assert obs["tactile"][fmt].shape == MODEL.tactile_shape(fmt), fmt
    assert obs["tactile"]["force6d"].shape == (4, 6) and obs["tactile"]["marker2d"].shape == (4, 63, 2)
    assert obs["contact"].shape == ()
    assert obs["instruction"].shape == (16,) and obs["instruction"].dtype == jnp.int32
    assert s.success.shape == (2,)
    for leaf in jax.tree.leaves((obs, s.data.qpos, s.data.qvel)):
      assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
    assert float(obs["images"].min()) >= 0 and float(obs["images"].max()) <= 1
  np.testing.assert_allclose(first[0].obs["state"], HOME_ACTION, atol=1e-3)


def test_cameras_see_the_scene(first):
  img = np.asarray(first[0].obs["images"])
  for cam in img:  # each view has structure, not one flat colour
    assert cam.reshape(-1, 3).std(0).max() > 0.02


def test_wrong_action_shape_is_a_clear_error(env, first):
  with pytest.raises(ValueError, match=r"shape \(14,\)"):
    env.step(first[0], jnp.zeros(7))


def test_nonfinite_action_holds_the_last_target_and_is_flagged(fns, first):
  _, step = fns
  s = first[1]
  bad = jnp.asarray(HOME_ACTION).at[3].set(jnp.nan)
  s2 = step(s, bad)
  assert bool(s2.info["nonfinite_action"])
  np.testing.assert_array_equal(s2.info["target"], s.info["target"])
  assert np.all(np.isfinite(np.asarray(s2.data.qpos)))
  assert not bool(first[1].info["nonfinite_action"])


def test_same_seed_same_data(fns, first):
  reset, step = fns
  again = reset(jax.random.PRNGKey(0))
  for a, b in zip(jax.tree.leaves(again.params), jax.tree.leaves(first[0].params)):
    np.testing.assert_array_equal(a, b)
  s1 = step(again, jnp.asarray(HOME_ACTION))
  np.testing.assert_array_equal(s1.data.qpos, first[1].data.qpos)
  np.testing.assert_array_equal(s1.obs["images"], first[1].obs["images"])
  other = reset(jax.random.PRNGKey(1))
  assert not np.array_equal(other.data.qpos, first[0].data.qpos)


def test_vmapped_reset_randomizes_per_env(env):
  keys = jax.random.split(jax.random.PRNGKey(3), 4)
  params = jax.jit(jax.vmap(lambda k: env.spec.sample(env.h, k)))(keys)
  assert len({tuple(np.round(np.asarray(x), 4)) for x in params["obj_xy"].reshape(4, -1)}) == 4


def test_tokenizer_is_deterministic_and_round_trips():
  tok = language.tokenizer()
  ids = tok.encode("pick the red cube and place it on the blue plate")
  assert ids.shape == (16,) and ids[0] == tok.BOS and 0 in ids
  assert tok.decode(ids) == "pick the red cube and place it on the blue plate"
  again = language.Tokenizer.from_dict(tok.to_dict())
  np.testing.assert_array_equal(again.encode("stamp inside the zebra square"),
                                tok.encode("stamp inside the zebra square"))
  assert tok.decode(tok.encode("zebra")) == "zebra"  # byte fallback


def test_instruction_names_the_target(env, first):
  s = first[0]
  text = env.tokenizer.decode(s.obs["instruction"])
  assert text == env.spec.sentences[int(s.params["instruction"])]
  colour = list(language.COLOURS)
  target_colour_rgb = np.asarray(s.params["geom_rgb"])[env.h.geom(f"obj_{['cube', 'ball', 'bar'][int(s.params['target'])]}")]
  named = [c for c in colour if f" {c} " in f" {text} " and np.allclose(language.COLOURS[c], target_colour_rgb)]
  assert named


def test_xla_cpu_deadlock_workaround_is_in_effect():
  """envs_mjx adds the XLA:CPU scheduler flag that keeps 64+-env batched steps from deadlocking."""
  import os
  from envs_mjx import xla_cpu
  assert xla_cpu.FLAG in os.environ.get("XLA_FLAGS", "").split()
