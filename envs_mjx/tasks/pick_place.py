"""pick_place: grasp the named object with the right gripper and place it on the named plate.

Scene: a cube, a ball and a bar (one of each type, random distinct colours, random poses) and two
plates of other colours. The instruction names the target by colour and type and the plate by
colour. Hidden physics (mild; the task is the non-contact-rich control): object mass and pad
friction. Sub-stages: grasp (target lifted >= 3 cm while both right pads touch it) -> place
(target resting inside the named plate, released).

Privileged observation (`privileged`, world frame): [target object centre xyz (live), cos, sin of
the folded grasp yaw the controller uses, named plate centre xy, 0].
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import language, scene, scripted, tactile
from envs_mjx.task import Controller, TaskSpec, pad_normal, privileged_one_arm, set_free, uniform

OBJECTS = ("cube", "ball", "bar")
REST_Z = np.array([0.02, 0.02, 0.015], np.float32)  # resting height of each object's centre
PLATE_HALF = 0.055
SLOTS = np.array([[x, y] for y in (0.02, 0.17) for x in (-0.12, 0.03, 0.18)], np.float32)
NOMINAL_GRASP_N = 10.0  # the pad load the blind twin assumes once the gripper has closed
# Pad-object contact impedance of the cube and the bar. With the scene's default (very stiff) pair solimp the
# 20 N grip spreads over the contact points of each pad (four box-box points on the cube, two on the bar) and
# each penetrates only ~20 um, so any mm-scale jolt of the object (lift, start of transport) can open one pad's
# contact for a physics step; MJX reports no contact at positive distance (margin does not help), the
# force-driven finger then lunges millimetres into the object in one step and it is thrown out of the grasp (in
# ~60% of cube episodes; in ~1% of the oracle's bar episodes and a quarter of a policy's, whose grasps are less
# centred: docs/sim.md). A thrown bar spins up in free flight and can take the simulation to NaN. MuJoCo's
# standard, softer impedance (~0.17 mm penetration under the grip) keeps the contact closed: a compliant pad,
# as a tactile skin is (`scene.COMPLIANT_PAD_SOLIMP`). The ball (one point per pad) keeps the stiff default: the
# compliant pad measured no better on it.
PAD_SOLIMP = scene.COMPLIANT_PAD_SOLIMP
COMPLIANT_PAD = ("cube", "bar")


def build(s):
  geoms = {
      "cube": '<geom name="obj_cube" type="box" size="0.02 0.02 0.02" mass="0.1"/>',
      "ball": '<geom name="obj_ball" type="sphere" size="0.02" mass="0.1"/>',
      "bar": '<geom name="obj_bar" type="capsule" size="0.015 0.035" euler="0 1.5708 0" mass="0.1"/>',
  }
  for name, g in geoms.items():
    s.add_body(f'<body name="{name}" pos="0 0 0.1"><freejoint name="{name}_free"/>{g}</body>')
    # condim 6: rolling friction, so a released ball stops instead of rolling off the plate.
    s.add_pair(f"obj_{name}", "table", friction=(0.8, 0.8, 0.005, 0.002, 0.002), condim=6)
    s.add_pad_pairs(f"obj_{name}", arms=("right",), friction=(1.0,),
                    solimp=PAD_SOLIMP if name in COMPLIANT_PAD else None)
  for i in range(2):
    s.add_body(f'<body name="plate{i}" pos="0 0 0"><geom name="plate{i}" type="box"'
               f' size="{PLATE_HALF} {PLATE_HALF} 0.002" pos="0 0 0.002"/></body>')


SENTENCES = language.sentences("pick_place", colour=language.COLOUR_NAMES, object=OBJECTS,
                               target=language.COLOUR_NAMES)


def sample(h, key):
  k_slot, k_jit, k_yaw, k_col, k_tgt, k_plate, k_tmpl, k_mass, k_fric = jax.random.split(key, 9)
  slots = jax.random.permutation(k_slot, SLOTS.shape[0])[:5]
  xy = jnp.asarray(SLOTS)[slots] + uniform(k_jit, -0.025, 0.025, (5, 2))
  colours = jax.random.permutation(k_col, len(language.COLOURS))[:5]
  target = jax.random.randint(k_tgt, (), 0, 3)
  plate = jax.random.randint(k_plate, (), 0, 2)
  palette = jnp.asarray(np.array(list(language.COLOURS.values()), np.float32))
  geoms = [h.geom(f"obj_{o}") for o in OBJECTS] + [h.geom("plate0"), h.geom("plate1")]
  rgb = jnp.asarray(h.base_rgb).at[jnp.array(geoms)].set(palette[colours])
  tmpl = jax.random.randint(k_tmpl, (), 0, len(language.TEMPLATES["pick_place"]))
  instr = language.sentence_index(tmpl, (colours[target], target, colours[3 + plate]),
                                  (len(language.COLOURS), len(OBJECTS), len(language.COLOURS)))
  return {"obj_xy": xy[:3], "obj_yaw": uniform(k_yaw, -np.pi, np.pi, (3,)), "plate_xy": xy[3:],
          "target": target, "plate": plate, "geom_rgb": rgb, "instruction": instr.astype(jnp.int32),
          "mass": uniform(k_mass, 0.05, 0.3), "friction": uniform(k_fric, 0.7, 1.2)}


def apply(h, m, params):
  bodies = jnp.array([h.body(o) for o in OBJECTS])
  pos = m.body_pos.at[h.body("plate0"), :2].set(params["plate_xy"][0])
  pos = pos.at[h.body("plate1"), :2].set(params["plate_xy"][1])
  mass = m.body_mass.at[bodies[params["target"]]].set(params["mass"])
  pairs = jnp.array([h.pair(f"right_pad_{s}", f"obj_{o}") for o in OBJECTS for s in "ab"])
  fric = m.pair_friction.at[pairs, :2].set(params["friction"])
  return m.replace(body_pos=pos, body_mass=mass, pair_friction=fric)


def init_qpos(h, params, qpos):
  for i, o in enumerate(OBJECTS):
    pos = jnp.concatenate([params["obj_xy"][i], jnp.asarray(REST_Z[i:i + 1])])
    qpos = set_free(qpos, h.qadr(f"{o}_free"), pos, params["obj_yaw"][i])
  return qpos


def _target_pos(h, d, params):
  bodies = jnp.array([h.body(o) for o in OBJECTS])
  return d.xpos[bodies[params["target"]]]


def _pads_on_target(h, m, d, params):
  """[2] normal force of the target object on each right pad."""
  def one(i):
    g = h.geom(f"obj_{OBJECTS[i]}")
    return jnp.stack([jnp.linalg.norm(tactile.pair_force(m, d, (h.pad_geoms[p],), (g,)))
                      for p in (2, 3)])
  forces = jnp.stack([one(i) for i in range(3)])
  return forces[params["target"]]


def stages(h, m, d, params, task_state):
  p = _target_pos(h, d, params)
  rest = jnp.asarray(REST_Z)[params["target"]]
  held = jnp.all(_pads_on_target(h, m, d, params) > tactile.CONTACT_THRESHOLD)
  grasp = held & (p[2] > rest + 0.03)
  plate = params["plate_xy"][params["plate"]]
  inside = jnp.all(jnp.abs(p[:2] - plate) < PLATE_HALF)
  place = inside & (p[2] < rest + 0.01) & ~jnp.any(_pads_on_target(h, m, d, params) > 0.2)
  return jnp.stack([grasp, place]), task_state


# ---- scripted controller ------------------------------------------------------------------
# Phases: 0 above object, 1 descend, 2 close (touch: both pads loaded), 3 lift, 4 above plate,
#         5 lower, 6 open, 7 retreat.
TIMEOUTS = np.array([60, 30, 15, 30, 60, 30, 6, 0])


def _grasp_yaw(params):
  yaw = params["obj_yaw"][params["target"]]
  period = jnp.array([np.pi / 2, np.pi / 2, np.pi])[params["target"]]
  return scripted.wrap_yaw_sym(yaw, period)


def controller(h):
  def init(state):
    return scripted.init_cstate()

  def act(c, state, force6d):
    d, params = state.data, state.params
    obj = _target_pos(h, d, params)
    rest = jnp.asarray(REST_Z)[params["target"]]
    yaw = _grasp_yaw(params)
    plate = params["plate_xy"][params["plate"]]
    base = c["cmd"]
    g = lambda pos, grip: scripted.arm_goal(base, "right", scripted.pose7(pos, yaw, grip))
    above_obj = jnp.concatenate([obj[:2], jnp.array([rest + 0.1])])
    at_obj = jnp.concatenate([obj[:2], jnp.array([rest])])
    lifted = at_obj.at[2].set(0.14)
    above_plate = jnp.concatenate([plate, jnp.array([0.14])])
    at_plate = jnp.concatenate([plate, jnp.array([rest + 0.004])])
    goals = jnp.stack([g(above_obj, 0.0), g(at_obj, 0.0), g(at_obj, 1.0), g(lifted, 1.0),
                       g(above_plate, 1.0), g(at_plate, 1.0), g(at_plate, 0.0), g(above_plate, 0.0)])
    s = state.obs["state"]
    loaded = jnp.all(pad_normal(force6d)[2:] > 1.0)
    done = jnp.stack([
        scripted.near(s, goals[0], "right", 0.01), scripted.near(s, goals[1], "right", 0.006),
        loaded & (c["t"] >= 2), scripted.near(s, goals[3], "right", 0.015),
        scripted.near(s, goals[4], "right", 0.01), scripted.near(s, goals[5], "right", 0.008),
        c["t"] >= 4, jnp.zeros((), bool)])
    c = scripted.advance(c, goals, done, TIMEOUTS)
    return c["cmd"], c

  def nominal_touch(c, state):
    # The blind twin assumes the grasp load appears once the grip command has closed.
    closed = (c["cmd"][13] > 0.99) & (c["phase"] >= 2) & (c["phase"] <= 5)
    f = jnp.zeros((4, 6)).at[2:, 2].set(jnp.where(closed, NOMINAL_GRASP_N, 0.0))
    return f

  return Controller(init=init, act=act, nominal_touch=nominal_touch)


def privileged(h, m, d, params):
  """The target, its grasp yaw and the named plate: what the controller reaches and places with."""
  return privileged_one_arm(_target_pos(h, d, params), _grasp_yaw(params),
                            params["plate_xy"][params["plate"]])


SPEC = TaskSpec(
    name="pick_place", stage_names=("grasp", "place"), sentences=SENTENCES, build=build,
    sample=sample, apply=apply, init_qpos=init_qpos, stages=stages, controller=controller,
    privileged=privileged, contact_stage=None, acting_pads=(False, False, True, True), horizon=120,
    physics=1)  # 1 (2026-12-21): the compliant pad on the bar (PAD_SOLIMP)
