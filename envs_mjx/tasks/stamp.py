"""stamp: right gripper grasps the stamp, presses it on the named square in a force band for a
dwell without exceeding F_max, then places it on the tray.

Scene: a stamp (box base with four small rubber feet = the stamp face, box handle), three coloured
ink pads ("squares": the named one is the target, the others are distractors) and a grey tray.
Each ink pad is compliant: a box on a vertical slide joint with a spring (gravity compensated).
Hidden per env: the target pad's spring stiffness (log-uniform 600-8000 N/m) and a height
offset of its surface (uniform +-6 mm; one head-camera pixel is ~2.8 cm at the table). In series
with the gripper's z servo (2000 N/m) the force a given depth produces varies ~4x and its onset
by +-6 mm, so no fixed depth lands in the band; the right pads feel the press directly as the
stamp is pushed up in the grasp (the axial load, tared while the stamp hangs free).

Sub-stages: grasp (stamp lifted >= 3 cm while both right pads touch it) -> stamp (stamp face on
the target pad, centred within 3 cm, with the press force in [F_LO, F_HI] = [6, 8] N for DWELL = 8
consecutive control steps, and never above F_MAX = 10.5 N; forces sampled once per 0.04 s
control step) -> place (stamp resting on the tray, released).
Blind twin: its nominal touch assumes the nominal pad (2200 N/m, no offset), so it presses to
the depth that would give 7 N on the nominal pad and holds there.

Privileged observation (`privileged`, world frame; one arm: the left gripper never moves):
[stamp body origin xyz (base centre, live), cos, sin of the stamp's yaw folded to [-pi/4, pi/4)
(the controller's grasp yaw), target square centre xy, 0]. The tray xy is left out: the tray is
unique and grey, nothing to ground; the pad's hidden stiffness and height offset never enter.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import language, scene, scripted, tactile
from envs_mjx.task import Controller, TaskSpec, pad_normal, privileged_one_arm, set_free, uniform

F_LO, F_HI, F_MAX = 6.0, 8.0, 10.5  # N
F_TARGET = 0.5 * (F_LO + F_HI)
DWELL = 8  # control steps in the band
CENTRED = 0.03  # m: the stamp's centre within this of the target pad's, in x and in y
BASE_HALF = (0.03, 0.03, 0.012)
HANDLE_HALF = (0.012, 0.012, 0.025)
HANDLE_Z = BASE_HALF[2] + HANDLE_HALF[2]  # handle centre above the stamp's body origin
STAMP_MASS = 0.15
SQUARE_HALF = (0.045, 0.045, 0.01)
SQUARE_TOP = 2 * SQUARE_HALF[2]  # nominal pad surface height
STIFFNESS = (600.0, 8000.0)  # N/m, hidden (log-uniform)
STIFFNESS_NOMINAL = 2200.0
OFFSET = 0.006  # m, hidden height offset range (+-)
TRAY_HALF = 0.05
SLOTS = np.array([[x, y] for y in (0.03, 0.19) for x in (-0.14, 0.02, 0.18)], np.float32)
# The stamp face touches through four small rubber feet (spheres) under the base corners:
# sphere-box contacts stay smooth where a face-on box-box contact chatters between contact sets.
FOOT_R = 0.004
FOOT_XY = 0.024
REST_Z = BASE_HALF[2] + FOOT_R  # body origin height when the stamp stands on the table
GRIP_TCP_Z = REST_Z + HANDLE_Z  # TCP height when grasping the resting stamp's handle
FACE_BELOW_TCP = HANDLE_Z + REST_Z  # stamp face (feet bottom) below the TCP in the grasp
FEET = tuple(f"stamp_foot{i}" for i in range(4))


def build(s):
  bx, by, bz = BASE_HALF
  hx, hy, hz = HANDLE_HALF
  s.add_body(f"""
    <body name="stamp" pos="0 0 0.2"><freejoint name="stamp_free"/>
      <geom name="stamp_base" type="box" size="{bx} {by} {bz}" mass="{STAMP_MASS * 0.7}"/>
      <geom name="stamp_handle" type="box" size="{hx} {hy} {hz}" pos="0 0 {HANDLE_Z}" mass="{STAMP_MASS * 0.3}"
            rgba="0.45 0.3 0.2 1"/>
      {"".join(f'<geom name="stamp_foot{i}" type="sphere" size="{FOOT_R}" group="3" mass="0.001"'
               f' pos="{sx * FOOT_XY} {sy * FOOT_XY} {-bz}"/>'
               for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))))}
    </body>""")
  for foot in FEET:
    s.add_pair(foot, "table", friction=(0.8,))
  # condim 4: torsional friction keeps the hanging stamp from pivoting about the grasp axis. Compliant pads on the
  # handle (as pick_place's cube and bar): the stiff box-box contact let a grasp slip out (grasp 0.70 -> 0.81 for
  # the shipped checkpoint). Under the pyramidal cone a compliant contact creeps under the press's steady axial
  # load (the TCP slid ~0.24 mm per control step down the handle, and the grip's catch made force spikes above
  # F_MAX); the elliptic cone does not: the oracle's press 0.961 (stiff, pyramidal) -> 1.000. docs/sim.md.
  s.cone = "elliptic"
  s.add_pad_pairs("stamp_handle", arms=("right",), friction=(1.2, 1.2, 0.01, 0.0001, 0.0001), condim=4,
                  solimp=scene.COMPLIANT_PAD_SOLIMP)
  qx, qy, qz = SQUARE_HALF
  for i in range(3):
    s.add_body(f"""
      <body name="square{i}" pos="0 0 0" gravcomp="1">
        <joint name="square{i}_z" type="slide" axis="0 0 1" range="-0.03 0.01" stiffness="{STIFFNESS_NOMINAL}"
               damping="8" armature="0.5"/>
        <geom name="square{i}" type="box" size="{qx} {qy} {qz}" pos="0 0 {qz}" mass="0.05"/>
      </body>""")
    for foot in FEET:
      s.add_pair(foot, f"square{i}", friction=(0.8,))
  s.add_body(f'<body name="tray" pos="0 0 0"><geom name="tray" type="box" size="{TRAY_HALF} {TRAY_HALF} 0.0015"'
             f' pos="0 0 0.0015" rgba="0.5 0.5 0.52 1"/></body>')


SENTENCES = language.sentences("stamp", colour=language.COLOUR_NAMES)


def sample(h, key):
  k_slot, k_jit, k_yaw, k_col, k_tgt, k_tmpl, k_k, k_off = jax.random.split(key, 8)
  slots = jax.random.permutation(k_slot, SLOTS.shape[0])[:5]  # stamp, tray, 3 squares
  xy = jnp.asarray(SLOTS)[slots] + uniform(k_jit, -0.02, 0.02, (5, 2))
  colours = jax.random.permutation(k_col, len(language.COLOURS))[:3]
  target = jax.random.randint(k_tgt, (), 0, 3)
  palette = jnp.asarray(np.array(list(language.COLOURS.values()), np.float32))
  rgb = jnp.asarray(h.base_rgb).at[jnp.array([h.geom(f"square{i}") for i in range(3)])].set(palette[colours])
  tmpl = jax.random.randint(k_tmpl, (), 0, len(language.TEMPLATES["stamp"]))
  instr = language.sentence_index(tmpl, (colours[target],), (len(language.COLOURS),))
  return {"stamp_xy": xy[0], "stamp_yaw": uniform(k_yaw, -0.6, 0.6), "tray_xy": xy[1], "square_xy": xy[2:],
          "target": target, "geom_rgb": rgb, "instruction": instr.astype(jnp.int32),
          "stiffness": jnp.exp(uniform(k_k, np.log(STIFFNESS[0]), np.log(STIFFNESS[1]))),
          "offset": uniform(k_off, -OFFSET, OFFSET)}


def apply(h, m, params):
  sq = jnp.array([h.body(f"square{i}") for i in range(3)])
  onehot = jax.nn.one_hot(params["target"], 3)
  pos = m.body_pos.at[sq, :2].set(params["square_xy"]).at[sq, 2].set(onehot * params["offset"])
  pos = pos.at[h.body("tray"), :2].set(params["tray_xy"])
  joints = jnp.array([h.joint(f"square{i}_z") for i in range(3)])
  k = m.jnt_stiffness.at[joints].set(onehot * params["stiffness"] + (1 - onehot) * STIFFNESS_NOMINAL)
  return m.replace(body_pos=pos, jnt_stiffness=k)


def init_qpos(h, params, qpos):
  pos = jnp.concatenate([params["stamp_xy"], jnp.array([REST_Z])])
  return set_free(qpos, h.qadr("stamp_free"), pos, params["stamp_yaw"])


def init_task_state(h):
  return {"dwell": jnp.zeros((), jnp.int32), "peak": jnp.zeros(()), "force": jnp.zeros(())}


def square_forces(h, m, d):
  """[3] normal force of each ink pad on the stamp face (N)."""
  feet = tuple(h.geom(f) for f in FEET)
  return jnp.stack([tactile.pair_force(m, d, feet, (h.geom(f"square{i}"),))[2] for i in range(3)])


def press_force(h, m, d, params):
  """Normal force of the target pad on the stamp face (N)."""
  return square_forces(h, m, d)[params["target"]]


def off_centre(h, d, params):
  """How far the stamp is from the target pad's centre (m, the larger of |dx| and |dy|: centred below CENTRED)."""
  return jnp.max(jnp.abs(d.xpos[h.body("stamp")][:2] - params["square_xy"][params["target"]]))


def _pads_on_stamp(h, m, d):
  return jnp.stack([jnp.linalg.norm(tactile.pair_force(m, d, (h.pad_geoms[p],), (h.geom("stamp_handle"),)))
                    for p in (2, 3)])


def stages(h, m, d, params, ts):
  p = d.xpos[h.body("stamp")]
  held = jnp.all(_pads_on_stamp(h, m, d) > tactile.CONTACT_THRESHOLD)
  grasp = held & (p[2] > REST_Z + 0.03)
  f = press_force(h, m, d, params)
  centred = off_centre(h, d, params) < CENTRED
  in_band = (f >= F_LO) & (f <= F_HI) & centred
  dwell = jnp.where(in_band, ts["dwell"] + 1, 0)
  peak = jnp.maximum(ts["peak"], f)
  stamped = (dwell >= DWELL) & (peak <= F_MAX)
  on_tray = jnp.all(jnp.abs(p[:2] - params["tray_xy"]) < TRAY_HALF)
  place = on_tray & (p[2] < REST_Z + 0.01) & ~jnp.any(_pads_on_stamp(h, m, d) > 0.2)
  return jnp.stack([grasp, stamped, place]), {"dwell": dwell, "peak": peak, "force": f}


# ---- scripted controller ------------------------------------------------------------------
# Phases: 0 above stamp, 1 descend, 2 close (touch: both pads loaded), 3 lift, 4 hover over the
# target, 5 tare (shear with the stamp hanging), 6 approach until the press force is felt,
# 7 force servo in the band for the dwell, 8 lift, 9 above tray, 10 lower, 11 open, 12 retreat.
N_PHASES = 13
TIMEOUTS = np.array([60, 30, 15, 30, 60, 3, 40, 50, 30, 60, 30, 6, 0])
HOVER = 0.02  # stamp face above the nominal pad surface when hovering
APPROACH_STEP = 0.0012  # m per control step while approaching
SERVO_GAIN = 0.0005  # m per N of force error per control step
SERVO_MAX = 0.002
CONTACT_N = 1.0
SPEED = np.array([1, 1, 1, 0.8, 0.8, 1, 1, 1, 0.8, 0.8, 0.8, 1, 1], np.float32)  # slower while carrying
K_EFF_NOMINAL = 1.0 / (1.0 / STIFFNESS_NOMINAL + 1.0 / 2000.0)  # pad spring in series with the z servo


def pad_axial(force6d):
  """Total load of the right pads along the finger axis (pad +y = towards the fingertip)."""
  return jnp.sum(force6d[2:, 1] + force6d[2:, 4])


def press_estimate(force6d, tare):
  """Press force from the right pads: the stamp is pushed up (pad -y) in the grasp."""
  return tare - pad_axial(force6d)


def _grasp_yaw(h, d):
  """The stamp's yaw folded by its quarter-turn symmetry: the yaw the gripper grasps with."""
  return scripted.wrap_yaw_sym(scripted.quat_yaw(d.xquat[h.body("stamp")]), np.pi / 2)


def controller(h):
  def init(state):
    return scripted.init_cstate(tare=jnp.zeros(()), z=jnp.zeros(()), settled=jnp.zeros((), jnp.int32))

  def act(c, state, force6d):
    d, params = state.data, state.params
    p = d.xpos[h.body("stamp")]
    yaw = _grasp_yaw(h, d)
    sq = params["square_xy"][params["target"]]
    tray = params["tray_xy"]
    base = c["cmd"]
    g = lambda pos, grip, yw=yaw: scripted.arm_goal(base, "right", scripted.pose7(pos, yw, grip))
    xyz = lambda xy, z: jnp.concatenate([xy, jnp.reshape(z, (1,))])
    phase = c["phase"]
    est = press_estimate(force6d, c["tare"])
    # Vertical command of the contact phases (the stamp face's height = z - FACE_BELOW_TCP).
    z_hover = SQUARE_TOP + HOVER + FACE_BELOW_TCP
    z = jnp.where(phase == 6, c["z"] - APPROACH_STEP,
                  jnp.where(phase == 7, c["z"] - jnp.clip(SERVO_GAIN * (F_TARGET - est), -SERVO_MAX, SERVO_MAX),
                            z_hover))
    hold_yaw = c["cmd"][12]  # keep the grasp yaw once holding
    goals = jnp.stack([
        g(xyz(p[:2], GRIP_TCP_Z + 0.08), 0.0), g(xyz(p[:2], GRIP_TCP_Z), 0.0), g(xyz(p[:2], GRIP_TCP_Z), 1.0),
        g(xyz(p[:2], 0.16), 1.0, hold_yaw), g(xyz(sq, z_hover), 1.0, hold_yaw), g(xyz(sq, z_hover), 1.0, hold_yaw),
        g(xyz(sq, z), 1.0, hold_yaw), g(xyz(sq, z), 1.0, hold_yaw), g(xyz(sq, 0.16), 1.0, hold_yaw),
        g(xyz(tray, 0.16), 1.0, hold_yaw), g(xyz(tray, GRIP_TCP_Z + 0.006), 1.0, hold_yaw),
        g(xyz(tray, GRIP_TCP_Z + 0.006), 0.0, hold_yaw), g(xyz(tray, 0.16), 0.0, hold_yaw)])
    s = state.obs["state"]
    loaded = jnp.all(pad_normal(force6d)[2:] > 2.0)
    done = jnp.stack([
        scripted.near(s, goals[0], "right", 0.008), scripted.near(s, goals[1], "right", 0.005),
        loaded & (c["t"] >= 2), scripted.near(s, goals[3], "right", 0.015),
        scripted.near(s, goals[4], "right", 0.004, 0.05), c["t"] >= 2,
        est > CONTACT_N, c["settled"] >= DWELL + 3, scripted.near(s, goals[8], "right", 0.015),
        scripted.near(s, goals[9], "right", 0.01), scripted.near(s, goals[10], "right", 0.006),
        c["t"] >= 4, jnp.zeros((), bool)])
    # Tare during phase 5 (averaged); the contact phases track their own z command.
    tare = jnp.where(phase == 5, jnp.where(c["t"] == 0, pad_axial(force6d),
                                           0.5 * (c["tare"] + pad_axial(force6d))), c["tare"])
    # Steps in a row the felt press force has been near the target (the controller's own dwell).
    near_target = (phase == 7) & (jnp.abs(est - F_TARGET) < 0.3 * (F_HI - F_LO))
    settled = jnp.where(near_target, c["settled"] + 1, 0)
    c = {**c, "tare": tare, "z": jnp.where((phase == 6) | (phase == 7), z, z_hover), "settled": settled}
    c = scripted.advance(c, goals, done, TIMEOUTS, SPEED)
    return c["cmd"], c

  def nominal_touch(c, state):
    """Shear the controller expects: the nominal pad, no height offset, from its z command."""
    phase = c["phase"]
    holding = (c["cmd"][13] > 0.99) & (phase >= 2) & (phase <= 10)
    face = c["z"] - FACE_BELOW_TCP
    press = jnp.where((phase >= 6) & (phase <= 7), K_EFF_NOMINAL * jnp.maximum(0.0, SQUARE_TOP - face), 0.0)
    weight = STAMP_MASS * 9.81
    shear_y = jnp.where(holding & (phase >= 3), (weight - press) / 2, 0.0)
    f = jnp.zeros((4, 6))
    f = f.at[2:, 2].set(jnp.where(holding, 10.0, 0.0)).at[2:, 4].set(shear_y)
    return f

  return Controller(init=init, act=act, nominal_touch=nominal_touch)


def privileged(h, m, d, params):
  """The stamp, its grasp yaw and the named square: what the controller reaches and presses on."""
  return privileged_one_arm(d.xpos[h.body("stamp")], _grasp_yaw(h, d), params["square_xy"][params["target"]])


SPEC = TaskSpec(
    name="stamp", stage_names=("grasp", "stamp", "place"), sentences=SENTENCES, build=build,
    sample=sample, apply=apply, init_qpos=init_qpos, init_task_state=init_task_state, stages=stages,
    controller=controller, privileged=privileged, contact_stage=1, acting_pads=(False, False, True, True),
    horizon=200,
    physics=1)  # 1 (2026-12-21): the elliptic friction cone and compliant handle pads
