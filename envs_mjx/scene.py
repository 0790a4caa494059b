"""The dual floating-gripper scene: an MJCF builder that tasks add their objects to.

World frame: the table top is the plane z = 0, x to the right, y away from the robot, z up.
Two floating parallel-jaw grippers, `left` and `right`, each on six servoed joints
(slide x, slide y, slide z, hinge x, hinge y, hinge z: intrinsic XYZ Euler, so joint positions
*are* the 14-D state layout of docs/interfaces.md) driven by position actuators with bounded force,
plus two finger slide joints. The gripper frame's origin is the tool centre point (TCP) between
the fingertip pads; at zero rotation the fingers point down (-z) and close along y.

Why servoed joints rather than a mocap weld: a position actuator is a spring of known stiffness
with a force limit, so pressing on something gives a physical, bounded contact force that the pads
read (a mocap weld is a stiff soft-constraint whose force depends on solver settings), and the
measured state is just `qpos`. Gravity compensation (`gravcomp`) removes the servo sag.

Collisions: every geom has contype = conaffinity = 0 and all contacts come from explicit
`<pair>`s (pads vs objects, objects vs table, ...), so MJX only tests the few pairs a task needs.
Only the pads (and whatever a task adds) collide; finger and palm boxes are visual.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

ARMS = ("left", "right")
PAD_NAMES = ("left_pad_a", "left_pad_b", "right_pad_a", "right_pad_b")
CAMERA_NAMES = ("head", "left_wrist", "right_wrist")
POSE_JOINTS = ("x", "y", "z", "rx", "ry", "rz")

# Gripper geometry (metres).
FINGER_TRAVEL = 0.045  # per finger: 0 = closed on the centre line, FINGER_TRAVEL = fully open
PAD_HALF = (0.012, 0.02, 0.003)  # pad box half sizes in the pad frame: width, length, thickness
HOME = {"left": (-0.25, -0.05, 0.25), "right": (0.25, -0.05, 0.25)}

# Servo gains: translation [N/m], rotation [N m/rad], fingers [N/m]; force limits bound contact loads.
KP_POS, KV_POS, F_POS = 2000.0, 60.0, 80.0
KP_ROT, KV_ROT, T_ROT = 40.0, 1.5, 8.0
KP_GRIP, KV_GRIP, F_GRIP = 1000.0, 25.0, 25.0

# A compliant pad: MuJoCo's standard, softer contact impedance (~0.17 mm penetration under a 20 N grip) where the
# scene's default pair impedance is very stiff (~20 um). Tasks give it to the pad pairs of objects whose stiff
# contact opens under a jolt (pick_place's cube and bar) or lets a grasp slip (stamp's handle, with the elliptic
# cone): docs/sim.md.
COMPLIANT_PAD_SOLIMP = (0.9, 0.95, 0.001)
FRICTION_CONES = ("pyramidal", "elliptic")

WORKSPACE_LO = np.array([-0.45, -0.35, -0.02])
WORKSPACE_HI = np.array([0.45, 0.40, 0.45])


def _fmt(v) -> str:
  return " ".join(f"{float(x):.6g}" for x in np.atleast_1d(v))


def look_at_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> str:
  """MJCF `xyaxes` for a camera at `pos` looking at `target` (cameras look along their -z)."""
  f = np.asarray(target, float) - np.asarray(pos, float)
  f /= np.linalg.norm(f)
  x = np.cross(f, up)
  x /= np.linalg.norm(x)
  y = np.cross(x, f)
  return _fmt(np.concatenate([x, y]))


def _gripper_xml(arm: str, rgb) -> str:
  hx, hy, hz = PAD_HALF
  px, py, pz = HOME[arm]
  joints = "".join(
      f'<joint name="{arm}_{j}" type="{"slide" if i < 3 else "hinge"}" axis="{_fmt(np.eye(3)[i % 3])}"'
      f' damping="{KV_POS if i < 3 else KV_ROT}" armature="{0.0 if i < 3 else 0.01}" limited="false"/>'
      for i, j in enumerate(POSE_JOINTS))
  c = _fmt(rgb)
  fingers = []
  for side, sgn, xy in (("a", 1, "1 0 0 0 0 -1"), ("b", -1, "-1 0 0 0 0 -1")):
    # Pad frame: x across the finger, y towards the fingertip, z into the finger (away from the
    # grasped object), so a load pressing on the pad reads as +z normal force.
    fingers.append(f"""
      <body name="{arm}_finger_{side}" pos="0 0 0" gravcomp="1">
        <joint name="{arm}_finger_{side}" type="slide" axis="0 {sgn} 0" range="0 {FINGER_TRAVEL}"
               damping="{KV_GRIP}" armature="0.1" limited="true"/>
        <geom name="{arm}_finger_{side}_box" type="box" size="0.012 0.004 0.045"
              pos="0 {sgn * (2 * hz + 0.004)} 0.03" rgba="{c} 1" mass="0.05"/>
        <geom name="{arm}_pad_{side}" type="box" size="{hx} {hy} {hz}" pos="0 {sgn * hz} 0"
              xyaxes="{xy}" rgba="0.15 0.15 0.15 1" mass="0.01" friction="1.0 0.005 0.0001"/>
      </body>""")
  return f"""
    <body name="{arm}_gripper" pos="0 0 0" gravcomp="1">
      {joints}
      <inertial pos="0 0 0.06" mass="0.5" diaginertia="0.002 0.002 0.002"/>
      <geom name="{arm}_palm" type="box" size="0.02 0.07 0.012" pos="0 0 0.085" rgba="{c} 1" mass="0"/>
      <site name="{arm}_tcp" pos="0 0 0" size="0.005"/>
      <camera name="{arm}_wrist" pos="0 -0.04 0.07" xyaxes="1 0 0 0 0.94 0.34" fovy="75"/>
      {"".join(fingers)}
    </body>"""


@dataclasses.dataclass
class SceneBuilder:
  """Collects a task's bodies, contact pairs and assets; `xml()` returns the whole MJCF.

  Tasks call `add_body` (raw MJCF for one world body subtree), `add_pair` for each collision
  they need (geom names; optional friction / solref / condim), `add_asset` and `add_equality`.
  Every geom gets the one shared material (mjx.ray needs a material) and no implicit collisions.
  `cone` is the scene's friction cone (MuJoCo's `option/@cone`, one of FRICTION_CONES): "pyramidal" by default;
  a task's `build` sets "elliptic" where a steady press must not creep in the grasp (stamp).
  """

  timestep: float = 0.004
  cone: str = "pyramidal"
  gripper_rgb: dict = dataclasses.field(
      default_factory=lambda: {"left": (0.55, 0.55, 0.6), "right": (0.6, 0.55, 0.55)})
  bodies: list = dataclasses.field(default_factory=list)
  pairs: list = dataclasses.field(default_factory=list)
  assets: list = dataclasses.field(default_factory=list)
  equalities: list = dataclasses.field(default_factory=list)

  def add_body(self, xml: str) -> None:
    self.bodies.append(xml)

  def add_asset(self, xml: str) -> None:
    self.assets.append(xml)

  def add_equality(self, xml: str) -> None:
    self.equalities.append(xml)

  def add_pair(self, geom1: str, geom2: str, *, friction: Sequence[float] | None = None,
               solref: Sequence[float] | None = None, solimp: Sequence[float] | None = None, condim: int = 3,
               margin: float = 0.0) -> None:
    """An explicit collision pair. `friction` is (slide, slide, spin, roll, roll) or (slide,)."""
    attrs = f'geom1="{geom1}" geom2="{geom2}" condim="{condim}"'
    if friction is not None:
      f = tuple(friction)
      if len(f) == 1:
        f = (f[0], f[0], 0.005, 0.0001, 0.0001)
      attrs += f' friction="{_fmt(f)}"'
    if solref is not None:
      attrs += f' solref="{_fmt(solref)}"'
    if solimp is not None:
      attrs += f' solimp="{_fmt(solimp)}"'
    if margin:
      attrs += f' margin="{margin}"'
    self.pairs.append(f"<pair {attrs}/>")

  def add_pad_pairs(self, geom: str, arms: Sequence[str] = ARMS, **kw) -> None:
    """Pairs between `geom` and the pads of the given arms."""
    for arm in arms:
      for side in ("a", "b"):
        self.add_pair(f"{arm}_pad_{side}", geom, **kw)

  def xml(self) -> str:
    if self.cone not in FRICTION_CONES:
      raise ValueError(f"cone={self.cone!r}: expected one of {FRICTION_CONES}")
    act = []
    for arm in ARMS:
      for i, j in enumerate(POSE_JOINTS):
        kp, f = (KP_POS, F_POS) if i < 3 else (KP_ROT, T_ROT)
        act.append(f'<position name="{arm}_{j}" joint="{arm}_{j}" kp="{kp}" forcelimited="true"'
                   f' forcerange="{-f} {f}"/>')
      for side in ("a", "b"):
        act.append(f'<position name="{arm}_finger_{side}" joint="{arm}_finger_{side}" kp="{KP_GRIP}"'
                   f' forcelimited="true" forcerange="{-F_GRIP} {F_GRIP}" ctrllimited="true"'
                   f' ctrlrange="0 {FINGER_TRAVEL}"/>')
    head_pos = (0.0, -0.62, 0.62)
    return f"""
<mujoco model="envs_mjx">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{self.timestep}" integrator="Euler" cone="{self.cone}" iterations="6" ls_iterations="6"/>
  <asset>
    <material name="flat" specular="0" shininess="0"/>
    {"".join(self.assets)}
  </asset>
  <default>
    <geom contype="0" conaffinity="0" material="flat" solref="0.008 1" solimp="0.95 0.99 0.001"/>
    <pair solref="0.008 1" solimp="0.99 0.999 0.001"/>
  </default>
  <worldbody>
    <light pos="0 -0.3 1.2" dir="0 0.25 -1" directional="true"/>
    <geom name="table" type="plane" size="0.8 0.8 0.02" rgba="0.78 0.74 0.66 1"/>
    <camera name="head" pos="{_fmt(head_pos)}" xyaxes="{look_at_xyaxes(head_pos, (0.0, 0.08, 0.0))}" fovy="58"/>
    {"".join(_gripper_xml(a, self.gripper_rgb[a]) for a in ARMS)}
    {"".join(self.bodies)}
  </worldbody>
  <contact>
    {"".join(self.pairs)}
  </contact>
  <equality>
    {"".join(self.equalities)}
  </equality>
  <actuator>
    {"".join(act)}
  </actuator>
</mujoco>"""
