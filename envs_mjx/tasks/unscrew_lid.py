"""unscrew_lid: the left gripper holds the named jar, the right grips its lid and turns it open.

Scene: two jars of distinct colours (the named one is the target, the other a visual distractor),
each a box body with a round lid (a sphere: a round lid gives no corner to push on, so only
friction turns it; against a box pad a sphere makes one smooth contact, where a vertical capsule
parallel to the pad face makes two that switch between face and edge cases and can drop out).
The target jar stands on a free-spinning hinge, so it turns with the lid unless the left gripper
holds it; its lid turns on a hinge with friction loss.
Hidden per env: the lid's friction-loss torque (0.06-0.32 N m) and the pad-lid friction
coefficient (0.9-1.1). The grip that turns a stiff lid without slipping is up to ~5x the grip a
loose lid needs, and squeezing above F_CRUSH (20 N on a pad) cracks the lid, so the grip has to
be found by feel: the pads' tangential/normal ratio approaches the friction coefficient just
before they slip.

Sub-stages: left grasp (both left pads pressing the jar, > 1 N) -> right grasp (both right pads
pressing the lid, > 1 N) -> rotate (lid turned >= 1.2 rad relative to the jar, and no pad ever
pressed the lid above F_CRUSH for CRUSH_STEPS consecutive control steps).

Scripted controller: reach and grasp from privileged poses; then turn the gripper 2.0 rad in
small increments. With touch it pauses and tightens whenever the ratio exceeds SLIP_RATIO
(never beyond 0.75 F_CRUSH). The blind twin assumes the nominal lid (the loosest one, which its
light starting grip turns), so it never tightens and stiff lids slip in its grip.

Privileged observation (`privileged`, world frame): [target jar centre xyz (where the left
gripper holds it), its lid centre xyz (where the right gripper grips), 0, 0]. The hidden lid
friction and pad-lid friction never enter.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import scripted, tactile
from envs_mjx.task import Controller, TaskSpec, privileged_two_arms, uniform
from envs_mjx.tasks import _bimanual as bm

JAR_HALF = (0.035, 0.035, 0.05)
LID_R = 0.022  # lid (sphere) radius
LID_Z = 2 * JAR_HALF[2] + LID_R  # lid centre height
LID_FRICTION = (0.06, 0.32)  # N m friction loss, hidden
LID_FRICTION_NOMINAL = LID_FRICTION[0]
PAD_MU = (0.9, 1.1)  # pad-lid friction coefficient, hidden
F_CRUSH = 20.0  # N on one pad
CRUSH_STEPS = 3  # control steps above F_CRUSH that crack the lid
TURN_OK = 1.2  # rad of lid rotation for "rotate"
TURN_END = 2.0  # rad the gripper turns (the lid lags it by up to ~0.5 rad of creep and slip)
TURN_STEP = 0.032  # rad per control step (0.8 rad/s)
GRIP0 = 0.58  # starting grip on the lid (~3 N per pad)
GRIP_STEP = 0.03
SLIP_RATIO = 0.5
# Pad-lid impedance, a little softer than STIFF_SOLIMP (0.99 / 0.999, also the scene's pair default).
# Measured on 16 envs: with 0.999 the light hinged lid squeezed between two servoed pads shows
# 50-200 N single-step spikes during the turn (crush false positives); 0.95 / 0.99 has none but lets
# the friction creep (lid ~0.6 rad behind the gripper); 0.98 / 0.995 keeps peaks near the grip force.
LID_SOLIMP = (0.98, 0.995, 0.001)
SLOTS = np.array([[-0.02, 0.03], [0.08, 0.2]], np.float32)  # target / distractor jar places


def build(s):
  hx, hy, hz = JAR_HALF
  for name, joint in (("jar", '<joint name="jar_spin" type="hinge" axis="0 0 1" damping="0.05"/>'),
                      ("jar_other", "")):
    lid_joint = ('<joint name="lid_turn" type="hinge" axis="0 0 1" frictionloss="0.1" damping="0.02"'
                 ' armature="0.002"/>') if joint else ""
    s.add_body(f"""
      <body name="{name}" pos="0 0 {hz}">
        {joint}
        <geom name="{name}" type="box" size="{hx} {hy} {hz}" mass="0.3"/>
        <body name="{name}_lid" pos="0 0 {hz + LID_R}">
          {lid_joint}
          <geom name="{name}_lid" type="sphere" size="{LID_R}" rgba="0.85 0.85 0.8 1" mass="0.05"/>
        </body>
      </body>""")
  bm.add_stiff_pad_pairs(s, "jar", "left", 1.0)
  bm.add_stiff_pad_pairs(s, "jar_lid", "right", 1.0)


SENTENCES = bm.sentences("unscrew_lid")


def sample(h, key):
  k_swap, k_jit, k_col, k_fl, k_mu = jax.random.split(key, 5)
  xy = bm.shuffled_slots(k_swap, k_jit, SLOTS, 0.03)
  rgb, instr, _ = bm.colours_and_instruction(h, k_col, "unscrew_lid", [h.geom("jar")], [h.geom("jar_other")])
  return {"jar_xy": xy[0], "other_xy": xy[1], "geom_rgb": rgb, "instruction": instr,
          "lid_friction": uniform(k_fl, *LID_FRICTION), "pad_mu": uniform(k_mu, *PAD_MU)}


def _lid_pairs(h):
  return [h.pair(f"right_pad_{s}", "jar_lid") for s in "ab"]


def apply(h, m, params):
  pos = m.body_pos.at[h.body("jar"), :2].set(params["jar_xy"]).at[h.body("jar_other"), :2].set(params["other_xy"])
  fl = m.dof_frictionloss.at[h.dadr("lid_turn")].set(params["lid_friction"])
  pairs = jnp.asarray(_lid_pairs(h))
  fr = m.pair_friction.at[pairs, :2].set(params["pad_mu"])
  m = m.replace(body_pos=pos, dof_frictionloss=fl, pair_friction=fr)
  m = bm.stiffen(h, m, [h.pair(f"left_pad_{s}", "jar") for s in "ab"])
  return bm.stiffen(h, m, _lid_pairs(h), LID_SOLIMP)


def init_qpos(h, params, qpos):
  return qpos  # the jars sit on their hinges; apply places them


def init_task_state(h):
  return {"over": jnp.zeros((), jnp.int32), "crushed": jnp.zeros((), bool)}


def lid_angle(h, d):
  """Lid rotation relative to the jar (rad)."""
  return d.qpos[h.qadr("lid_turn")]


def stages(h, m, d, params, ts):
  f6 = tactile.force6d(m, d, h.pad_geoms)  # left pads touch only the jar, right pads only the lid
  # A crush is a sustained squeeze (CRUSH_STEPS control steps), not a one-sample contact spike.
  over = jnp.where(jnp.max(jnp.linalg.norm(f6[2:, :3], axis=-1)) > F_CRUSH, ts["over"] + 1, 0)
  crushed = ts["crushed"] | (over >= CRUSH_STEPS)
  rotate = (lid_angle(h, d) >= TURN_OK) & ~crushed
  return (jnp.stack([bm.both_loaded(f6, "left"), bm.both_loaded(f6, "right"), rotate]),
          {"over": over, "crushed": crushed})


# ---- scripted controller ------------------------------------------------------------------
# Phases: 0 left before the jar / right above the lid, 1 left in, 2 left close (touch: loaded),
# 3 right down, 4 right close (light grip), 5 turn (touch: tighten on slip), 6 hold.
TIMEOUTS = np.array([50, 20, 15, 30, 8, 0, 0])
N_PHASES = 7


def controller(h):
  def init(state):
    return scripted.init_cstate(grip=jnp.asarray(GRIP0), yaw=jnp.zeros(()))

  def act(c, state, force6d):
    jar = state.params["jar_xy"]
    phase = c["phase"]
    left_pre = bm.side_pose(bm.xyz(jar - jnp.array([0.10, 0.0]), JAR_HALF[2]), 0.0)
    left_in = bm.side_pose(bm.xyz(jar - jnp.array([0.03, 0.0]), JAR_HALF[2]), 0.0)
    left_hold = left_in.at[6].set(1.0)
    r_above = scripted.pose7(bm.xyz(jar, LID_Z + 0.10), 0.0, 0.0)
    r_at = scripted.pose7(bm.xyz(jar, LID_Z), 0.0, 0.0)
    # Touch: slipping when the shear/normal ratio nears the friction limit.
    n = jnp.sum(jnp.linalg.norm(force6d[2:, :3], axis=-1))
    t = jnp.sum(jnp.linalg.norm(force6d[2:, 3:], axis=-1))
    slipping = t > SLIP_RATIO * n
    can_tighten = jnp.max(jnp.linalg.norm(force6d[2:, :3], axis=-1)) < 0.75 * F_CRUSH
    tighten = (phase == 5) & slipping & can_tighten & (c["grip"] < 1.0)
    grip = jnp.where(tighten, jnp.minimum(c["grip"] + GRIP_STEP, 1.0), c["grip"])
    yaw = jnp.where((phase == 5) & ~tighten, jnp.minimum(c["yaw"] + TURN_STEP, TURN_END), c["yaw"])
    r_grip = r_at.at[6].set(grip)
    r_turn = r_grip.at[5].set(yaw)
    goals = jnp.stack([bm.two_arm_goal(left_pre, r_above), bm.two_arm_goal(left_in, r_above),
                       bm.two_arm_goal(left_hold, r_above), bm.two_arm_goal(left_hold, r_at),
                       bm.two_arm_goal(left_hold, r_grip), bm.two_arm_goal(left_hold, r_turn),
                       bm.two_arm_goal(left_hold, r_turn)])
    s = state.obs["state"]
    done = jnp.stack([
        scripted.near(s, goals[0], "left", 0.01) & scripted.near(s, goals[0], "right", 0.01),
        scripted.near(s, goals[1], "left", 0.006),
        bm.both_loaded(force6d, "left") & (c["t"] >= 3),
        scripted.near(s, goals[3], "right", 0.005),
        c["t"] >= 8,
        yaw >= TURN_END,
        jnp.zeros((), bool)])
    c = scripted.advance({**c, "grip": grip, "yaw": yaw}, goals, done, TIMEOUTS)
    return c["cmd"], c

  def nominal_touch(c, state):
    """The nominal (loosest) lid: the servo's squeeze and the shear of its friction torque."""
    f = bm.nominal_hold(c, "left", 2, N_PHASES)
    squeeze = jnp.where(c["phase"] >= 4, bm.grip_force(LID_R, c["cmd"][13]), 0.0)
    shear = jnp.where(c["phase"] == 5, LID_FRICTION_NOMINAL / (2 * LID_R) / 2, 0.0)
    return f.at[2:, 2].set(squeeze).at[2:, 3].set(shear)

  return Controller(init=init, act=act, nominal_touch=nominal_touch)


def privileged(h, m, d, params):
  """The jar the left gripper holds and the lid the right grips (live poses)."""
  return privileged_two_arms(d.geom_xpos[h.geom("jar")], d.geom_xpos[h.geom("jar_lid")])


SPEC = TaskSpec(
    name="unscrew_lid", stage_names=("left_grasp", "right_grasp", "rotate"), sentences=SENTENCES,
    build=build, sample=sample, apply=apply, init_qpos=init_qpos, init_task_state=init_task_state,
    stages=stages, controller=controller, privileged=privileged, contact_stage=2,
    acting_pads=(False, False, True, True), horizon=150)
