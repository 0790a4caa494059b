"""unzip_bag: the left gripper holds the named bag by its tab, the right pulls the zipper along its
hidden curved track.

Scene: two flat bags of distinct colours (the named one is the target, the other a visual
distractor). The target bag slides on the table along the pull (a slide joint with friction
loss), so a pull drags it unless the left gripper holds its fin. The zipper pull (a small round tab) rides on
a circular-arc track under the flap: a hinge about the arc centre (arc length = progress, with
friction loss = the zipper's drag) and a stiff radial spring (the lateral play of the slider).
Hidden per env: the track's start heading (+-0.4 rad), its curvature (2.5-6 1/m, either sign)
and the drag (1-2.5 N). Nothing of the track is drawn; the tab is round, so no camera sees where
the track goes. Pulling off the track loads the slider sideways: above F_JAM it jams for good.

Sub-stages: left grasp (both left pads pressing the fin, > 1 N) -> right grasp (both right pads
pressing the tab, > 1 N) -> unzip half (progress >= L/2 without a jam) -> unzip full (progress
>= L - 1 cm without a jam). A jam: lateral spring force > F_JAM once the slider has moved 5 mm.

Scripted controller: grasps from privileged poses (the tab is visible), then pulls along a
heading that starts at the nominal (straight, +x) track. With touch, the lateral force that the
tab puts on the right pads steers it: the heading turns and the gripper gives way towards the
force, so it follows the arc. The blind twin feels the nominal straight track (no lateral load),
so it pulls straight on and jams where the real track curves away.

Privileged observation (`privileged`, world frame): [target bag's fin centre xyz (the left
grasp), zipper tab centre xyz (the right grasp; live, so during the pull it traces the track as
the cameras would see the tab move), 0, 0]. The track's heading, curvature and drag never enter.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import scripted, tactile
from envs_mjx.task import Controller, TaskSpec, privileged_two_arms, uniform
from envs_mjx.tasks import _bimanual as bm

BAG_HALF = (0.15, 0.07, 0.015)
FIN_HALF, FIN_X = (0.012, 0.015, 0.025), -0.13  # the tab the left gripper holds (bag frame)
FIN_Z = 2 * BAG_HALF[2] + FIN_HALF[2]  # fin centre height above the table
P0 = np.array([-0.07, 0.0], np.float32)  # pull start in the bag frame
TAB_R, TAB_HL = 0.007, 0.012
TAB_Z = 0.045  # tab centre height above the table
L = 0.12  # zipper length (m of arc)
K_LAT, F_JAM = 2000.0, 2.5  # slider lateral stiffness (N/m) and jam force (N)
HEADING = 0.4  # rad, hidden start heading range (+-)
CURVATURE = (2.5, 6.0)  # 1/m, hidden, random sign
DRAG = (1.0, 2.5)  # N, hidden
DRAG_NOMINAL = 1.75
SLIDER_MASS = 0.05  # kg: effective mass of the slider along the track (hinge armature)
SLOTS = np.array([[-0.02, 0.05], [-0.02, 0.22]], np.float32)  # target / distractor bag places
PULL_SPEED = 0.03  # m/s once ramped up
STEER_GAIN = 0.015  # rad of heading per N of lateral load per control step
YIELD_GAIN = 0.0006  # m of lateral give per N per control step
PULL_END = L + 0.035  # commanded pull length: the gripper path lags the arc by up to ~2 cm


def build(s):
  bx, by, bz = BAG_HALF
  fx, fy, fz = FIN_HALF
  slider = f"""
        <body name="zip_track" pos="0 0.3 0">
          <joint name="zip_turn" type="hinge" axis="0 0 1" frictionloss="0.5" armature="0.005" damping="0.01"/>
          <inertial pos="0 0 0" mass="0.01" diaginertia="1e-5 1e-5 1e-5"/>
          <body name="zip_pull" pos="0.3 0 {TAB_Z - 2 * bz + bz}">
            <joint name="zip_lat" type="slide" axis="1 0 0" stiffness="{K_LAT}" damping="5" range="-0.015 0.015"/>
            <geom name="zip_tab" type="capsule" size="{TAB_R} {TAB_HL}" rgba="0.8 0.8 0.8 1" mass="0.01"/>
          </body>
        </body>"""
  for name, inner in (("bag", '<joint name="bag_x" type="slide" axis="1 0 0" damping="20" frictionloss="2"/>'
                       + slider), ("bag_other", "")):
    s.add_body(f"""
      <body name="{name}" pos="0 0 {bz}">
        {inner}
        <geom name="{name}" type="box" size="{bx} {by} {bz}" mass="0.3"/>
        <geom name="{name}_fin" type="box" size="{fx} {fy} {fz}" pos="{FIN_X} 0 {bz + fz}" mass="0.02"/>
      </body>""")
  bm.add_stiff_pad_pairs(s, "bag_fin", "left", 1.0)
  bm.add_stiff_pad_pairs(s, "zip_tab", "right", 1.0)


SENTENCES = bm.sentences("unzip_bag")


def sample(h, key):
  k_swap, k_jit, k_col, k_head, k_curv, k_sign, k_drag = jax.random.split(key, 7)
  xy = bm.shuffled_slots(k_swap, k_jit, SLOTS, 0.02)
  rgb, instr, _ = bm.colours_and_instruction(h, k_col, "unzip_bag", [h.geom("bag"), h.geom("bag_fin")],
                                             [h.geom("bag_other"), h.geom("bag_other_fin")])
  sign = jnp.where(jax.random.bernoulli(k_sign), 1.0, -1.0)
  return {"bag_xy": xy[0], "other_xy": xy[1], "geom_rgb": rgb, "instruction": instr,
          "heading": uniform(k_head, -HEADING, HEADING), "curvature": sign * uniform(k_curv, *CURVATURE),
          "drag": uniform(k_drag, *DRAG)}


def track_frame(params):
  """Arc centre (bag frame, [2]), radius, and the track body's quaternion for the hidden arc.

  The arc starts at P0 with heading `heading` and turns with `curvature`; the track body's x axis
  points from the centre to P0 and its z axis is flipped for negative curvature, so the hinge's
  positive angle always runs along the zipper.
  """
  a, k = params["heading"], params["curvature"]
  sgn = jnp.sign(k)
  radius = 1.0 / jnp.abs(k)
  left_normal = jnp.stack([-jnp.sin(a), jnp.cos(a)])
  centre = jnp.asarray(P0) + sgn * radius * left_normal
  psi = a - sgn * np.pi / 2
  c, s = jnp.cos(psi / 2), jnp.sin(psi / 2)
  z = jnp.zeros_like(c)
  quat = jnp.where(sgn > 0, jnp.stack([c, z, z, s]), jnp.stack([z, c, s, z]))
  return centre, radius, quat, sgn


def apply(h, m, params):
  centre, radius, quat, sgn = track_frame(params)
  track, pull = h.body("zip_track"), h.body("zip_pull")
  pos = m.body_pos.at[h.body("bag"), :2].set(params["bag_xy"]).at[h.body("bag_other"), :2].set(params["other_xy"])
  pos = pos.at[track].set(jnp.concatenate([centre, jnp.zeros(1)]))
  pos = pos.at[pull].set(jnp.stack([radius, 0.0, sgn * (TAB_Z - BAG_HALF[2])]))
  dof = h.dadr("zip_turn")
  m = m.replace(body_pos=pos, body_quat=m.body_quat.at[track].set(quat),
                dof_frictionloss=m.dof_frictionloss.at[dof].set(params["drag"] * radius),
                dof_armature=m.dof_armature.at[dof].set(SLIDER_MASS * radius**2))
  return bm.stiffen(h, m, [h.pair(f"left_pad_{s}", "bag_fin") for s in "ab"]
                    + [h.pair(f"right_pad_{s}", "zip_tab") for s in "ab"])


def init_qpos(h, params, qpos):
  return qpos


def init_task_state(h):
  return {"jammed": jnp.zeros((), bool), "progress": jnp.zeros(())}


def progress(h, d, params):
  """Arc length the slider has travelled along the zipper (m)."""
  return d.qpos[h.qadr("zip_turn")] / jnp.abs(params["curvature"])


def lateral_force(h, d):
  """Sideways load on the slider (N): the radial spring's force."""
  return K_LAT * jnp.abs(d.qpos[h.qadr("zip_lat")])


def stages(h, m, d, params, ts):
  f6 = tactile.force6d(m, d, h.pad_geoms)
  p = progress(h, d, params)
  jammed = ts["jammed"] | ((lateral_force(h, d) > F_JAM) & (p > 0.005))
  now = jnp.stack([bm.both_loaded(f6, "left"), bm.both_loaded(f6, "right"),
                   (p >= L / 2) & ~jammed, (p >= L - 0.01) & ~jammed])
  return now, {"jammed": jammed, "progress": p}


# ---- scripted controller ------------------------------------------------------------------
# Phases: 0 above fin / above tab, 1 both down, 2 both close (touch: loaded), 3 pull (touch:
# steer by the lateral load), 4 hold.
N_PHASES = 5
TIMEOUTS = np.array([50, 30, 15, 0, 0])
RIGHT_YAW = np.pi / 2  # the right pads close along the nominal track, the lateral load is shear


def controller(h):
  def init(state):
    return scripted.init_cstate(xy=jnp.zeros(2), psi=jnp.zeros(()), s=jnp.zeros(()))

  def act(c, state, force6d):
    d = state.data
    phase, s = c["phase"], state.obs["state"]
    fin = d.geom_xpos[h.geom("bag_fin")]
    tab = d.geom_xpos[h.geom("zip_tab")]
    pulling = phase == 3
    tv = jnp.stack([jnp.cos(c["psi"]), jnp.sin(c["psi"])])
    nv = jnp.stack([-jnp.sin(c["psi"]), jnp.cos(c["psi"])])
    lat = jnp.dot(bm.pads_world_force(d, h.pad_geoms, force6d)[:2], nv)
    speed = PULL_SPEED * jnp.minimum(1.0, 0.3 + c["t"] * 0.04)
    step = jnp.where(c["s"] < PULL_END, speed * 0.04, 0.0)
    xy = jnp.where(pulling, c["xy"] + step * tv + YIELD_GAIN * lat * nv, tab[:2])
    psi = jnp.where(pulling, c["psi"] + STEER_GAIN * lat, 0.0)
    s_new = jnp.where(pulling, c["s"] + step, 0.0)
    left_above = scripted.pose7(bm.xyz(fin, FIN_Z + 0.08), 0.0, 0.0)
    left_at = scripted.pose7(bm.xyz(fin, FIN_Z), 0.0, 0.0)
    r_above = scripted.pose7(bm.xyz(tab, TAB_Z + 0.08), RIGHT_YAW, 0.0)
    r_at = scripted.pose7(bm.xyz(tab, TAB_Z), RIGHT_YAW, 0.0)
    r_pull = scripted.pose7(bm.xyz(xy, TAB_Z), RIGHT_YAW, 1.0)
    left_hold = left_at.at[6].set(1.0)
    goals = jnp.stack([bm.two_arm_goal(left_above, r_above), bm.two_arm_goal(left_at, r_at),
                       bm.two_arm_goal(left_hold, r_at.at[6].set(1.0)), bm.two_arm_goal(left_hold, r_pull),
                       bm.two_arm_goal(left_hold, r_pull)])
    done = jnp.stack([
        scripted.near(s, goals[0], "left", 0.01) & scripted.near(s, goals[0], "right", 0.01),
        scripted.near(s, goals[1], "left", 0.005) & scripted.near(s, goals[1], "right", 0.004),
        bm.both_loaded(force6d, "left") & bm.both_loaded(force6d, "right") & (c["t"] >= 3),
        s_new >= PULL_END,
        jnp.zeros((), bool)])
    c = scripted.advance({**c, "xy": xy, "psi": psi, "s": s_new}, goals, done, TIMEOUTS)
    return c["cmd"], c

  def nominal_touch(c, state):
    """Grasp loads and the drag of the nominal straight zipper: no lateral load."""
    d = state.data
    f = bm.nominal_hold(c, "left", 2, N_PHASES) + bm.nominal_hold(c, "right", 2, N_PHASES)
    drag = jnp.where(c["phase"] == 3, DRAG_NOMINAL, 0.0)
    tv = jnp.stack([jnp.cos(c["psi"]), jnp.sin(c["psi"]), 0.0])
    shear = bm.right_pad_shear(h, d, -drag * tv)  # the drag pulls the pads back
    return f.at[2:, 3:].set(shear)

  return Controller(init=init, act=act, nominal_touch=nominal_touch)


def privileged(h, m, d, params):
  """The fin the left gripper holds and the tab the right pulls (what the controller reaches for)."""
  return privileged_two_arms(d.geom_xpos[h.geom("bag_fin")], d.geom_xpos[h.geom("zip_tab")])


SPEC = TaskSpec(
    name="unzip_bag", stage_names=("left_grasp", "right_grasp", "unzip_half", "unzip_full"),
    sentences=SENTENCES, build=build, sample=sample, apply=apply, init_qpos=init_qpos,
    init_task_state=init_task_state, stages=stages, controller=controller, privileged=privileged,
    contact_stage=2, acting_pads=(False, False, True, True), horizon=180)
