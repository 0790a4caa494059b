"""Pieces shared by the bimanual contact-rich tasks (`wipe_vase`, `unscrew_lid`, `unzip_bag`).

In all three the left gripper holds a base object (vase, jar, bag) that would otherwise move, the
right gripper grasps a tool (sponge, lid, zipper pull) and the contact phase is decided by touch.
The hidden physics lives in each task module; here are only the common mechanics: instruction and
colours, grasp poses, pad loads in the world frame, the servo's nominal grip force and stiff
contact pairs (MuJoCo's default pair impedance lets a held object creep under a few newtons).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import language, scene as scene_lib, scripted
from envs_mjx.task import uniform

STIFF_SOLREF = (0.004, 1.0)  # pad-object pairs: hard contact, so friction holds like Coulomb
STIFF_SOLIMP = (0.99, 0.999, 0.001)
FIRM_SOLIMP = (0.95, 0.99, 0.001)  # for light free bodies: 0.999 is ill-conditioned in float32
HOLD_N = 1.0  # N per pad: the pad counts as holding the object
NOMINAL_GRASP_N = 10.0  # N per pad the blind twin assumes once a full grip has closed
SIDE_PITCH = -np.pi / 2  # gripper pitch with the fingers pointing +x (closing along y)
PALETTE = np.array(list(language.COLOURS.values()), np.float32)


def add_stiff_pad_pairs(s, geom: str, arm: str, friction: float) -> None:
  """Pad pairs of one arm against `geom`, with the hard contact of `STIFF_SOLREF`."""
  s.add_pad_pairs(geom, arms=(arm,), friction=(friction,), solref=STIFF_SOLREF)


def stiffen(h, m, pairs, solimp=STIFF_SOLIMP):
  """`m` with `solimp` on the given pair indices (the builder's pairs take no solimp)."""
  idx = jnp.asarray(pairs, jnp.int32)
  return m.replace(pair_solimp=m.pair_solimp.at[idx, :3].set(jnp.asarray(solimp, jnp.float32)))


def colours_and_instruction(h, key, task: str, target_geoms, distractor_geoms):
  """Random distinct colours for the target and a distractor, and the instruction naming the target.

  Returns (geom_rgb [ngeom, 3], instruction int32, colour ids [2]).
  """
  k_col, k_tmpl = jax.random.split(key)
  col = jax.random.permutation(k_col, len(language.COLOURS))[:2]
  pal = jnp.asarray(PALETTE)
  rgb = jnp.asarray(h.base_rgb)
  rgb = rgb.at[jnp.asarray(target_geoms)].set(pal[col[0]])
  rgb = rgb.at[jnp.asarray(distractor_geoms)].set(pal[col[1]])
  tmpl = jax.random.randint(k_tmpl, (), 0, len(language.TEMPLATES[task]))
  instr = language.sentence_index(tmpl, (col[0],), (len(language.COLOURS),))
  return rgb, instr.astype(jnp.int32), col


def sentences(task: str):
  return language.sentences(task, colour=language.COLOUR_NAMES)


def shuffled_slots(key_swap, key_jitter, slots, jitter: float):
  """The two object slots `[2, 2]` in random order, each jittered by up to `jitter` metres."""
  slots = jnp.asarray(slots)
  swapped = jnp.where(jax.random.bernoulli(key_swap), slots[::-1], slots)
  return swapped + uniform(key_jitter, -jitter, jitter, (2, 2))


def right_pad_shear(h, d, world_force):
  """A world force `[3]` shared by the two right pads, in each right pad's frame -> `[2, 3]`."""
  rot = d.geom_xmat[jnp.asarray(h.pad_geoms[2:])]  # [2, 3, 3]
  return jnp.einsum("pji,j->pi", rot, world_force / 2)


def pads_world_force(d, pad_geoms, force6d, pads=(2, 3)):
  """[3] world-frame force that the grasped object puts on the given pads (sum of normal + shear)."""
  idx = jnp.asarray([pad_geoms[p] for p in pads])
  rot = d.geom_xmat[idx]  # [P, 3, 3], columns = pad axes in world
  f = force6d[jnp.asarray(pads), :3] + force6d[jnp.asarray(pads), 3:]
  return jnp.einsum("pij,pj->i", rot, f)


def both_loaded(force6d, arm: str, thr: float = HOLD_N):
  """Whether both pads of `arm` carry a normal load above `thr`."""
  i = 0 if arm == "left" else 2
  return jnp.all(jnp.linalg.norm(force6d[i:i + 2, :3], axis=-1) > thr)


def grip_force(half_width, grip):
  """Per-pad normal force (N) the finger servos press with on an object of `half_width` (m)."""
  ctrl = scene_lib.FINGER_TRAVEL * (1.0 - jnp.clip(grip, 0.0, 1.0))
  return jnp.clip(scene_lib.KP_GRIP * (half_width - ctrl), 0.0, scene_lib.F_GRIP)


def nominal_hold(c, arm: str, first: int, last: int, load=NOMINAL_GRASP_N):
  """[4, 6] pad reading the blind twin expects: `load` on `arm`'s pads while its grip is closed
  in phases [first, last], nothing elsewhere."""
  g = c["cmd"][6 if arm == "left" else 13]
  on = (g > 0.99) & (c["phase"] >= first) & (c["phase"] <= last)
  i = 0 if arm == "left" else 2
  return jnp.zeros((4, 6)).at[i:i + 2, 2].set(jnp.where(on, load, 0.0))


def xyz(xy, z):
  return jnp.concatenate([jnp.asarray(xy)[:2], jnp.reshape(jnp.asarray(z, jnp.float32), (1,))])


def two_arm_goal(left7, right7):
  """[14] goal from both arms' 7-D poses."""
  return jnp.concatenate([left7, right7])


def side_pose(pos, grip):
  """Left-arm 7-D pose with the fingers pointing +x (grasping the side of an object)."""
  return scripted.pose7(pos, 0.0, grip, pitch=SIDE_PITCH)
