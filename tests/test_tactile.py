"""Touch physics sanity: known loads read as known forces; markers and images follow the load."""
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs_mjx import tactile

PAD_HALF = (0.02, 0.02)

# A static pad facing up (its frame rotated 180 deg about x, so pad +z points down, into the
# "finger"), and a free box resting on it. MuJoCo's standard pair impedance (solimp 0.9 0.95): with a
# near-rigid one (0.99 0.999) the four box-box contact points penetrate only microns, some open and
# close from step to step and the reading chatters between 6 and 15 N around the 9.81 N mean (seen on
# this CPU; the same mechanism threw cubes out of the pick_place grasp, see docs/sim.md).
XML = """
<mujoco>
  <compiler angle="radian"/>
  <option timestep="0.002" cone="pyramidal"/>
  <asset><material name="flat"/></asset>
  <default><geom contype="0" conaffinity="0" material="flat"/>
    <pair solref="0.008 1" solimp="0.9 0.95 0.001"/></default>
  <worldbody>
    <geom name="pad" type="box" size="{pad} {pad} 0.003" pos="0 0 -0.003" euler="3.14159265 0 0"/>
    <body name="box" pos="0 0 {z}"><freejoint/>{load}</body>
  </worldbody>
  <contact>{pairs}</contact>
</mujoco>"""
BOX = ('<geom name="box" type="box" size="0.012 0.012 0.005" mass="{mass}"/>',
       '<pair geom1="pad" geom2="box" friction="0.5 0.5 0.005 0.0001 0.0001"/>', 0.0049)
# A sled: a box standing on four small spheres (smooth sphere-box contacts while sliding).
SLED = ('<geom type="box" size="0.012 0.012 0.001" pos="0 0 0.003" mass="{mass}"/>' + "".join(
    f'<geom name="foot{i}" type="sphere" size="0.002" pos="{x} {y} 0" mass="0.001"/>'
    for i, (x, y) in enumerate(((0.01, 0.01), (0.01, -0.01), (-0.01, 0.01), (-0.01, -0.01)))),
    "".join(f'<pair geom1="pad" geom2="foot{i}" friction="0.5 0.5 0.005 0.0001 0.0001"/>' for i in range(4)),
    0.0019)


def model(mass, pad=0.02, load=BOX):
  geoms, pairs, z = load
  xml = XML.replace("{load}", geoms).replace("{pairs}", pairs).replace("{z}", str(z))
  return mujoco.MjModel.from_xml_string(xml.replace("{mass}", str(mass)).replace("{pad}", str(pad)))


@functools.partial(jax.jit, static_argnums=2)
def _settle_steps(m, d, steps):
  """`steps` physics steps in one program; the model is an argument, so loads of one shape share the compile."""
  return jax.lax.fori_loop(0, steps, lambda _, d: mjx.step(m, d), d)


# the sensor in one program per pad set (eagerly, every op of the contact pipeline compiles on its own)
_read = jax.jit(tactile.read, static_argnums=(3, 4, 5))


def settle(mass, push=0.0, steps=1000, pad=0.02, load=BOX):
  mj = model(mass, pad, load)
  m = mjx.put_model(mj)
  d = mjx.make_data(m)
  if push:
    d = d.replace(xfrc_applied=d.xfrc_applied.at[1, 0].set(push))
  d = _settle_steps(m, d, steps)
  pad = (mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, "pad"),)
  return m, d, pad


@pytest.fixture(scope="module")
def rest():
  return {mass: settle(mass) for mass in (1.0, 2.0)}


def test_one_kg_on_a_pad_reads_its_weight(rest):
  m, d, pad = rest[1.0]
  f = np.asarray(tactile.force6d(m, d, pad))
  assert f.shape == (1, 6)
  np.testing.assert_allclose(f[0, :3], [0.0, 0.0, 9.81], atol=0.05 * 9.81)
  assert np.linalg.norm(f[0, 3:]) < 0.05 * 9.81


def test_tangential_force_opposes_sliding():
  # Push the box along +x harder than friction holds it: it slides, and friction drags the pad
  # along +x (the force on the box, -x, opposes its sliding).
  m, d, pad = settle(1.0, push=6.5, steps=60, pad=0.1, load=SLED)
  assert float(d.qvel[0]) > 0.01  # sliding along +x
  f = np.asarray(tactile.force6d(m, d, pad))[0]
  # pad frame = world rotated 180 deg about x: world +x is pad +x.
  assert f[3] > 0.8 * 0.5 * f[2] > 0  # sliding friction ~ mu * normal, along +x
  assert abs(f[4]) < 0.1 * f[3]


def test_marker2d_and_vt_image_are_zero_without_contact_and_grow_with_load(rest):
  key = jax.random.PRNGKey(0)
  mj = model(1.0)
  mj.qpos0[2] = 0.3
  m = mjx.put_model(mj)
  d = jax.jit(mjx.forward)(m, mjx.make_data(m))
  free = _read(key, m, d, (0,), PAD_HALF, tactile.SensorConfig())
  assert np.all(np.asarray(free["marker2d"]) == 0)
  img = np.asarray(free["vt_image"])
  assert img.shape == (1, 16, 16, 3) and np.all(img[..., 0] == 0) and np.allclose(img[..., 1:], 0.5)
  reads = {mass: _read(key, *rest[mass][:2], rest[mass][2], PAD_HALF, tactile.SensorConfig()) for mass in (1.0, 2.0)}
  marker = {k: np.abs(np.asarray(v["marker2d"])).sum() for k, v in reads.items()}
  red = {k: np.asarray(v["vt_image"])[..., 0].sum() for k, v in reads.items()}
  assert 0 < marker[1.0] < marker[2.0]
  assert 0 < red[1.0] < red[2.0]
  assert np.asarray(reads[1.0]["marker2d"]).shape == (1, 63, 2)


def test_contact_label_threshold():
  f = jnp.zeros((4, 6)).at[2, 2].set(0.6)
  assert float(tactile.contact_label(f, (False, False, True, True))) == 1.0
  assert float(tactile.contact_label(f, (True, True, False, False))) == 0.0
  assert float(tactile.contact_label(f.at[2, 2].set(0.4), (True, True, True, True))) == 0.0


def test_sensor_options_are_off_by_default_and_change_the_reading(rest):
  m, d, pad = rest[1.0]
  key = jax.random.PRNGKey(1)
  ideal = tactile.read(key, m, d, pad, PAD_HALF)
  np.testing.assert_allclose(ideal["force6d"], tactile.force6d(m, d, pad), rtol=1e-6)
  sat = tactile.read(key, m, d, pad, PAD_HALF, tactile.SensorConfig(saturation=5.0))
  assert float(jnp.linalg.norm(sat["force6d"][0, :3])) == pytest.approx(5.0, rel=1e-3)
  drop = tactile.read(key, m, d, pad, PAD_HALF, tactile.SensorConfig(dropout=1.0))
  assert float(jnp.abs(drop["force6d"]).sum()) == 0.0
  noisy = tactile.read(key, m, d, pad, PAD_HALF, tactile.SensorConfig(noise_std=0.5))
  assert not np.allclose(noisy["force6d"], ideal["force6d"])
