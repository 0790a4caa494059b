"""wipe_vase: the left gripper steadies the named vase by its neck, the right picks up a sponge and
wipes the vase's round belly from below the equator up towards the neck.

Scene: two vases of distinct colours (the named one is the target, the other a visual distractor):
a sphere belly and a capsule neck. The target vase slides on the table (planar slide joints with
friction loss), so a wipe pushes it away unless the left gripper holds the neck. The sponge is a
free box handle with a round foam tip (sphere) that touches the belly.
Hidden per env: the belly radius (R0 +- 5 mm, under one head-camera pixel) and the foam-vase
friction (0.2-0.5). The servo in series with the foam makes ~850 N/m: a 5 mm radius error is a
4 N force error, more than the wipe band [F_LO, F_HI] is wide, so the press depth must be found
by feel: the grasped sponge's reaction shows on the right pads as shear along the belly normal.

Sub-stages: left grasp (both left pads pressing the neck, > 1 N) -> right grasp (both right pads
on the sponge and the sponge lifted >= 2 cm) -> wipe half -> wipe full. The wiped arc (elevation
-25 to +45 degrees on the +x side of the belly) is split in N_CELLS cells; a cell is wiped when
the foam presses it with a force in [F_LO, F_HI] (sampled once per control step). Wipe half =
the lower half of the cells wiped; wipe full = all of them; both fail for good once the foam has
pressed above F_MAX or touched the neck.

Scripted controller: grasps from privileged poses, then sweeps the elevation angle along a
circle around the belly centre; with touch an admittance loop moves the sponge along the belly
normal to hold the pad-measured press force at F_TARGET. The blind twin assumes the nominal
radius R0 (it feels the force a nominal belly would give at its commanded depth), so it presses
at the nominal depth: too hard on a larger vase, not at all on a smaller one.

Privileged observation (`privileged`, world frame): [target vase neck centre xyz (live: the vase
slides; 5 mm below where the left gripper holds it), sponge body origin xyz (the handle centre,
live), 0, 0]. The hidden belly radius and foam friction never enter.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import scripted, tactile
from envs_mjx.task import Controller, TaskSpec, privileged_two_arms, set_free, uniform
from envs_mjx.tasks import _bimanual as bm

R0, DR = 0.05, 0.005  # belly radius nominal and hidden range (+-)
BELLY_Z = 0.065  # belly centre height
NECK_R = 0.016
NECK = (0.03, 0.13)  # neck capsule axis from/to heights above the belly centre
HOLD_Z = BELLY_Z + 0.085  # left TCP height on the neck
FOAM_R = 0.014
HANDLE_HALF = (0.02, 0.018, 0.015)
FOAM_X = -0.032  # foam centre in the sponge frame
SPONGE_MASS = 0.085
SPONGE_OFFSET = np.array([0.22, 0.0], np.float32)  # sponge rest xy relative to the vase
F_LO, F_HI, F_MAX, F_TARGET = 2.2, 4.0, 10.0, 3.0  # N
K_NOMINAL = 850.0  # N/m: press force per metre of commanded depth (servo + foam, nominal belly)
TH0, TH1 = np.deg2rad(-25.0), np.deg2rad(45.0)  # wiped elevation range
N_CELLS = 8
FRICTION = (0.2, 0.5)
FOAM_SOLREF = (0.04, 1.5)  # foam-vase contact: soft and overdamped (timeconst, dampratio)
SLOTS = np.array([[-0.02, 0.06], [0.06, 0.24]], np.float32)  # target / distractor vase places
SWEEP_STEP = np.deg2rad(25.0) * 0.04  # rad per control step
SWEEP_EXTRA = np.deg2rad(12.0)  # most the command may run past TH1 (the neck is beyond)
APPROACH_STEP = 0.001  # m per control step
ADMITTANCE = 0.0003  # m per N of force error per control step
ADMITTANCE_MAX = 0.0008


def build(s):
  for name, joints in (("vase", '<joint name="vase_x" type="slide" axis="1 0 0" damping="20" frictionloss="1"/>'
                                '<joint name="vase_y" type="slide" axis="0 1 0" damping="20" frictionloss="1"/>'),
                       ("vase_other", "")):
    s.add_body(f"""
      <body name="{name}" pos="0 0 {BELLY_Z}">
        {joints}
        <geom name="{name}_belly" type="sphere" size="{R0}" mass="0.4"/>
        <geom name="{name}_neck" type="capsule" fromto="0 0 {NECK[0]} 0 0 {NECK[1]}" size="{NECK_R}" mass="0.05"/>
      </body>""")
  hx, hy, hz = HANDLE_HALF
  s.add_body(f"""
    <body name="sponge" pos="0 0 {hz}"><freejoint name="sponge_free"/>
      <geom name="sponge_handle" type="box" size="{hx} {hy} {hz}" rgba="0.9 0.8 0.2 1" mass="{SPONGE_MASS - 0.005}"/>
      <geom name="sponge_foam" type="sphere" size="{FOAM_R}" pos="{FOAM_X} 0 0" rgba="0.95 0.9 0.55 1" mass="0.005"/>
    </body>""")
  bm.add_stiff_pad_pairs(s, "vase_neck", "left", 1.0)
  bm.add_stiff_pad_pairs(s, "sponge_handle", "right", 1.0)
  s.add_pair("sponge_handle", "table", friction=(0.5,))
  s.add_pair("sponge_foam", "vase_belly", friction=(0.3,))  # default (soft) impedance: foam
  s.add_pair("sponge_foam", "vase_neck", friction=(0.3,))


SENTENCES = bm.sentences("wipe_vase")


def sample(h, key):
  k_swap, k_jit, k_col, k_r, k_mu = jax.random.split(key, 5)
  xy = bm.shuffled_slots(k_swap, k_jit, SLOTS, 0.03)
  rgb, instr, _ = bm.colours_and_instruction(
      h, k_col, "wipe_vase", [h.geom("vase_belly"), h.geom("vase_neck")],
      [h.geom("vase_other_belly"), h.geom("vase_other_neck")])
  return {"vase_xy": xy[0], "other_xy": xy[1], "geom_rgb": rgb, "instruction": instr,
          "radius": uniform(k_r, R0 - DR, R0 + DR), "friction": uniform(k_mu, *FRICTION),
          "foam_solref": jnp.asarray(FOAM_SOLREF, jnp.float32)}


def _pad_pairs(h):
  return [h.pair(f"left_pad_{s}", "vase_neck") for s in "ab"] + [h.pair(f"right_pad_{s}", "sponge_handle") for s in "ab"]


def apply(h, m, params):
  pos = m.body_pos.at[h.body("vase"), :2].set(params["vase_xy"]).at[h.body("vase_other"), :2].set(params["other_xy"])
  belly = h.geom("vase_belly")
  size = m.geom_size.at[belly, 0].set(params["radius"])
  rbound = m.geom_rbound.at[belly].set(params["radius"])
  foam = h.pair("sponge_foam", "vase_belly")
  fr = m.pair_friction.at[foam, :2].set(params["friction"])
  sr = m.pair_solref.at[foam].set(params["foam_solref"])
  m = m.replace(body_pos=pos, geom_size=size, geom_rbound=rbound, pair_friction=fr, pair_solref=sr)
  return bm.stiffen(h, m, _pad_pairs(h), bm.FIRM_SOLIMP)  # the sponge is a light free body


def _sponge_rest(params):
  return params["vase_xy"] + jnp.asarray(SPONGE_OFFSET)


def init_qpos(h, params, qpos):
  return set_free(qpos, h.qadr("sponge_free"), bm.xyz(_sponge_rest(params), HANDLE_HALF[2]))


def init_task_state(h):
  return {"wiped": jnp.zeros(N_CELLS, bool), "failed": jnp.zeros((), bool), "force": jnp.zeros(())}


def stages(h, m, d, params, ts):
  f6 = tactile.force6d(m, d, h.pad_geoms)
  foam, belly, neck = h.geom("sponge_foam"), h.geom("vase_belly"), h.geom("vase_neck")
  rel = d.geom_xpos[foam] - d.geom_xpos[belly]
  normal = rel / jnp.maximum(jnp.linalg.norm(rel), 1e-6)
  f = jnp.maximum(0.0, jnp.dot(tactile.pair_force(m, d, (foam,), (belly,)), normal))  # press, not drag
  f_neck = jnp.linalg.norm(tactile.pair_force(m, d, (foam,), (neck,)))
  th = jnp.arctan2(rel[2], rel[0])
  cell = jnp.clip(jnp.floor((th - TH0) / (TH1 - TH0) * N_CELLS), 0, N_CELLS - 1).astype(jnp.int32)
  in_band = (f >= F_LO) & (f <= F_HI) & (rel[0] > 0)
  wiped = ts["wiped"].at[cell].set(ts["wiped"][cell] | in_band)
  failed = ts["failed"] | (f > F_MAX) | (f_neck > 0.5)
  lifted = d.xpos[h.body("sponge")][2] > HANDLE_HALF[2] + 0.02
  now = jnp.stack([bm.both_loaded(f6, "left"), bm.both_loaded(f6, "right") & lifted,
                   jnp.all(wiped[:N_CELLS // 2]) & ~failed, jnp.all(wiped) & ~failed])
  return now, {"wiped": wiped, "failed": failed, "force": f}


# ---- scripted controller ------------------------------------------------------------------
# Phases: 0 left before the neck / right above the sponge, 1 both in, 2 both close (touch:
# loaded), 3 lift the sponge, 4 clear of the belly at the start angle, 5 near it (tare the
# sponge's weight), 6 approach until the press is felt, 7 sweep with the admittance loop, 8 back off.
N_PHASES = 9
TIMEOUTS = np.array([50, 30, 15, 30, 40, 10, 25, 0, 0])
RHO_CLEAR, RHO_NEAR = R0 + FOAM_R + 0.035, R0 + FOAM_R + 0.01


def _normal(th):
  return jnp.stack([jnp.cos(th), jnp.zeros_like(th), jnp.sin(th)])


def controller(h):
  def init(state):
    return scripted.init_cstate(th=jnp.asarray(TH0, jnp.float32), rho=jnp.asarray(RHO_CLEAR, jnp.float32),
                                off=jnp.zeros(3), tare=jnp.zeros(3))

  def act(c, state, force6d):
    d, params = state.data, state.params
    phase, s = c["phase"], state.obs["state"]
    vase = params["vase_xy"]
    centre = bm.xyz(vase, BELLY_Z)
    sponge = _sponge_rest(params)
    # Offset TCP - foam centre of the held sponge, measured live: the sponge tilts in the grasp
    # under the press, and the foam, not the TCP, has to follow the circle.
    foam = d.geom_xpos[h.geom("sponge_foam")]
    off = s[7:10] - foam
    pads = bm.pads_world_force(d, h.pad_geoms, force6d)
    tare = jnp.where(phase == 5, pads, c["tare"])
    press = jnp.dot(pads - tare, _normal(c["th"]))
    approach = (phase == 6) & (press < F_LO)
    sweep = phase == 7
    rho = jnp.where(phase <= 4, RHO_CLEAR, jnp.where(phase == 5, RHO_NEAR, c["rho"]))
    rho = jnp.where(approach, rho - APPROACH_STEP, rho)
    rho = jnp.where(sweep, rho + jnp.clip(ADMITTANCE * (press - F_TARGET), -ADMITTANCE_MAX, ADMITTANCE_MAX), rho)
    rho = jnp.where(phase == 8, c["rho"] + 0.002, rho)
    # The sweep ends when the foam itself (it lags the command as the sponge tilts in the grasp)
    # has passed the last cell.
    rel = foam - d.geom_xpos[h.geom("vase_belly")]
    foam_th = jnp.arctan2(rel[2], rel[0])
    th = jnp.where(sweep, jnp.minimum(c["th"] + SWEEP_STEP, TH1 + SWEEP_EXTRA), c["th"])
    wipe_tcp = centre + rho * _normal(th) + off
    left_pre = bm.side_pose(bm.xyz(vase - jnp.array([0.10, 0.0]), HOLD_Z), 0.0)
    left_in = bm.side_pose(bm.xyz(vase - jnp.array([0.005, 0.0]), HOLD_Z), 0.0)
    left_hold = left_in.at[6].set(1.0)
    r_above = scripted.pose7(bm.xyz(sponge, HANDLE_HALF[2] + 0.08), 0.0, 0.0)
    r_at = scripted.pose7(bm.xyz(sponge, HANDLE_HALF[2]), 0.0, 0.0)
    r_lift = scripted.pose7(bm.xyz(sponge, 0.135), 0.0, 1.0)
    r_wipe = scripted.pose7(wipe_tcp, 0.0, 1.0)
    goals = jnp.stack([bm.two_arm_goal(left_pre, r_above), bm.two_arm_goal(left_in, r_at),
                       bm.two_arm_goal(left_hold, r_at.at[6].set(1.0)), bm.two_arm_goal(left_hold, r_lift)]
                      + [bm.two_arm_goal(left_hold, r_wipe)] * 5)
    done = jnp.stack([
        scripted.near(s, goals[0], "left", 0.01) & scripted.near(s, goals[0], "right", 0.01),
        scripted.near(s, goals[1], "left", 0.006) & scripted.near(s, goals[1], "right", 0.005),
        bm.both_loaded(force6d, "left") & bm.both_loaded(force6d, "right") & (c["t"] >= 3),
        scripted.near(s, goals[3], "right", 0.015),
        scripted.near(s, goals[4], "right", 0.01),
        scripted.near(s, goals[5], "right", 0.004) & (c["t"] >= 3),
        ~approach & (c["t"] >= 1),
        (foam_th >= TH1 + 0.02) | (th >= TH1 + SWEEP_EXTRA),
        jnp.zeros((), bool)])
    c = scripted.advance({**c, "th": th, "rho": rho, "off": off, "tare": tare}, goals, done, TIMEOUTS)
    return c["cmd"], c

  def nominal_touch(c, state):
    """Grasp loads, the sponge's weight, and the press a nominal belly gives at the commanded depth."""
    d = state.data
    f = bm.nominal_hold(c, "left", 2, N_PHASES) + bm.nominal_hold(c, "right", 2, N_PHASES)
    carrying = (c["cmd"][13] > 0.99) & (c["phase"] >= 3)
    weight = jnp.array([0.0, 0.0, -SPONGE_MASS * 9.81])
    depth = jnp.maximum(0.0, R0 + FOAM_R - c["rho"])
    press = jnp.where((c["phase"] >= 6) & (c["phase"] <= 7), K_NOMINAL * depth, 0.0)
    world = jnp.where(carrying, weight + press * _normal(c["th"]), jnp.zeros(3))
    shear = bm.right_pad_shear(h, d, world)
    return f.at[2:, 3:].set(shear)

  return Controller(init=init, act=act, nominal_touch=nominal_touch)


def privileged(h, m, d, params):
  """The neck the left gripper steadies and the sponge the right picks up (live poses)."""
  return privileged_two_arms(d.geom_xpos[h.geom("vase_neck")], d.xpos[h.body("sponge")])


SPEC = TaskSpec(
    name="wipe_vase", stage_names=("left_grasp", "right_grasp", "wipe_half", "wipe_full"),
    sentences=SENTENCES, build=build, sample=sample, apply=apply, init_qpos=init_qpos,
    init_task_state=init_task_state, stages=stages, controller=controller, privileged=privileged,
    contact_stage=2, acting_pads=(False, False, True, True), horizon=190)
