"""open_drawer: grasp the handle of the named drawer with the right gripper and pull it open.

Scene: two small cabinets (random distinct colours and positions), each with one drawer on a
slide joint that opens towards the robot (-y) and a bar handle standing 3.5 cm off its front.
The instruction names the drawer by colour. Hidden physics (mild; non-contact-rich control):
the target drawer's slide damping and friction loss. Sub-stages: grasp handle (both right pads
touch the target handle) -> open (drawer pulled out >= 9 of its 12 cm).

Privileged observation (`privileged`, world frame): [target handle centre xyz (live), cos 0 = 1,
sin 0 = 0 (the controller grasps at zero yaw), xy the controller pulls the handle to (the closed
handle's xy moved TRAVEL - 5 mm towards the robot), 0].
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import language, scripted, tactile
from envs_mjx.task import Controller, TaskSpec, pad_normal, privileged_one_arm, uniform

CAB_HALF = (0.08, 0.08, 0.065)
TRAVEL = 0.12
OPEN_AT = 0.09
HANDLE_HALF = (0.04, 0.008, 0.008)
HANDLE_OFF = 0.035  # handle centre in front of the drawer face
HANDLE_Z = 0.065
SLOTS_X = np.array([-0.2, 0.0, 0.2], np.float32)
CAB_Y = 0.25


def build(s):
  cx, cy, cz = CAB_HALF
  hx, hy, hz = HANDLE_HALF
  for i in range(2):
    s.add_body(f"""
      <body name="cabinet{i}" pos="0 {CAB_Y} 0">
        <geom name="cabinet{i}" type="box" size="{cx} {cy} {cz}" pos="0 0 {cz}" rgba="0.6 0.5 0.4 1"/>
        <body name="drawer{i}" pos="0 {-cy} {cz}">
          <joint name="drawer{i}" type="slide" axis="0 -1 0" range="0 {TRAVEL}" damping="4" frictionloss="1"
                 armature="0.2"/>
          <geom name="drawer{i}_front" type="box" size="{cx - 0.01} 0.006 {cz - 0.012}" pos="0 -0.006 0" mass="0.3"/>
          <geom name="drawer{i}_tray" type="box" size="{cx - 0.015} {cy * 0.9} 0.004" pos="0 {cy * 0.9} {-cz + 0.02}"
                group="3" mass="0.2"/>
          <geom name="handle{i}" type="box" size="{hx} {hy} {hz}" pos="0 {-HANDLE_OFF} {HANDLE_Z - cz}"
                rgba="0.2 0.2 0.22 1" mass="0.05"/>
          <geom name="handle{i}_post" type="box" size="{hx * 0.9} {HANDLE_OFF / 2} 0.003"
                pos="0 {-HANDLE_OFF / 2} {HANDLE_Z - cz}" rgba="0.2 0.2 0.22 1" mass="0.01"/>
        </body>
      </body>""")
    s.add_pad_pairs(f"handle{i}", arms=("right",), friction=(1.0,))


SENTENCES = language.sentences("open_drawer", colour=language.COLOUR_NAMES)


def sample(h, key):
  k_slot, k_jx, k_jy, k_col, k_tgt, k_tmpl, k_damp, k_fric = jax.random.split(key, 8)
  slots = jax.random.permutation(k_slot, 3)[:2]
  x = jnp.asarray(SLOTS_X)[slots] + uniform(k_jx, -0.02, 0.02, (2,))
  y = CAB_Y + uniform(k_jy, -0.03, 0.03, (2,))
  colours = jax.random.permutation(k_col, len(language.COLOURS))[:2]
  target = jax.random.randint(k_tgt, (), 0, 2)
  palette = jnp.asarray(np.array(list(language.COLOURS.values()), np.float32))
  ids = jnp.array([[h.geom(f"cabinet{i}"), h.geom(f"drawer{i}_front")] for i in range(2)])
  rgb = jnp.asarray(h.base_rgb).at[ids[:, 0]].set(0.75 * palette[colours]).at[ids[:, 1]].set(palette[colours])
  tmpl = jax.random.randint(k_tmpl, (), 0, len(language.TEMPLATES["open_drawer"]))
  instr = language.sentence_index(tmpl, (colours[target],), (len(language.COLOURS),))
  return {"cab_xy": jnp.stack([x, y], -1), "target": target, "geom_rgb": rgb,
          "instruction": instr.astype(jnp.int32),
          "damping": uniform(k_damp, 2.0, 8.0), "frictionloss": uniform(k_fric, 0.5, 3.0)}


def apply(h, m, params):
  cabs = jnp.array([h.body(f"cabinet{i}") for i in range(2)])
  pos = m.body_pos.at[cabs, :2].set(params["cab_xy"])
  dofs = jnp.array([h.dadr(f"drawer{i}") for i in range(2)])
  tgt = dofs[params["target"]]
  return m.replace(body_pos=pos, dof_damping=m.dof_damping.at[tgt].set(params["damping"]),
                   dof_frictionloss=m.dof_frictionloss.at[tgt].set(params["frictionloss"]))


def init_qpos(h, params, qpos):
  return qpos


def _opening(h, d, params):
  q = jnp.stack([d.qpos[h.qadr(f"drawer{i}")] for i in range(2)])
  return q[params["target"]]


def _handle_pos(h, d, params):
  return jnp.stack([d.geom_xpos[h.geom(f"handle{i}")] for i in range(2)])[params["target"]]


def _pads_on_handle(h, m, d, params):
  f = jnp.stack([jnp.stack([jnp.linalg.norm(tactile.pair_force(m, d, (h.pad_geoms[p],), (h.geom(f"handle{i}"),)))
                            for p in (2, 3)]) for i in range(2)])
  return f[params["target"]]


def stages(h, m, d, params, task_state):
  grasp = jnp.all(_pads_on_handle(h, m, d, params) > tactile.CONTACT_THRESHOLD)
  return jnp.stack([grasp, _opening(h, d, params) >= OPEN_AT]), task_state


# ---- scripted controller ------------------------------------------------------------------
# Phases: 0 above handle, 1 descend, 2 close (touch: both pads loaded), 3 pull, 4 release, 5 retreat.
TIMEOUTS = np.array([60, 30, 15, 60, 6, 0])
SPEED = np.array([1, 1, 1, 0.5, 1, 1], np.float32)
OPEN_GRIP = 0.7  # mostly closed: the back pad must fit between handle and drawer face


def controller(h):
  def init(state):
    return scripted.init_cstate(pull_y=jnp.zeros(()))

  def act(c, state, force6d):
    d, params = state.data, state.params
    hp = _handle_pos(h, d, params)
    base = c["cmd"]
    g = lambda pos, grip: scripted.arm_goal(base, "right", scripted.pose7(pos, 0.0, grip))
    above = hp.at[2].set(HANDLE_Z + 0.1)
    # Pull from where the handle started (the closed drawer's handle position, from the cabinet pose).
    start = jnp.where(c["phase"] <= 2, hp[1], c["pull_y"])
    pulled = jnp.stack([hp[0], start - TRAVEL + 0.005, HANDLE_Z])
    retreat = pulled.at[1].add(-0.04).at[2].set(HANDLE_Z + 0.1)
    goals = jnp.stack([g(above, OPEN_GRIP), g(hp, OPEN_GRIP), g(hp, 1.0), g(pulled, 1.0), g(pulled, 0.0),
                       g(retreat, 0.0)])
    s = state.obs["state"]
    loaded = jnp.all(pad_normal(force6d)[2:] > 2.0)
    done = jnp.stack([scripted.near(s, goals[0], "right", 0.008), scripted.near(s, goals[1], "right", 0.004),
                      loaded & (c["t"] >= 2), scripted.near(s, goals[3], "right", 0.01), c["t"] >= 4,
                      jnp.zeros((), bool)])
    c = {**c, "pull_y": start}
    c = scripted.advance(c, goals, done, TIMEOUTS, SPEED)
    return c["cmd"], c

  def nominal_touch(c, state):
    closed = (c["cmd"][13] > 0.99) & (c["phase"] >= 2) & (c["phase"] <= 3)
    return jnp.zeros((4, 6)).at[2:, 2].set(jnp.where(closed, 10.0, 0.0))

  return Controller(init=init, act=act, nominal_touch=nominal_touch)


def _pulled_xy(params):
  """Where the controller pulls the handle to: the closed handle (from the cabinet pose), pulled out."""
  cab = params["cab_xy"][params["target"]]
  return jnp.stack([cab[0], cab[1] - CAB_HALF[1] - HANDLE_OFF - TRAVEL + 0.005])


def privileged(h, m, d, params):
  """The target handle and where it is pulled to (the controller's grasp yaw is always 0)."""
  return privileged_one_arm(_handle_pos(h, d, params), 0.0, _pulled_xy(params))


SPEC = TaskSpec(
    name="open_drawer", stage_names=("grasp_handle", "open"), sentences=SENTENCES, build=build,
    sample=sample, apply=apply, init_qpos=init_qpos, stages=stages, controller=controller,
    privileged=privileged, contact_stage=None, acting_pads=(False, False, True, True), horizon=110)
