"""Input faults: bad values flagged per sample inside jit, and clear errors outside it.

Shapes and dtypes are checked when a function is traced (`observations`). Values are only known when the
program runs, and a jitted program cannot raise, so each sample gets a fault code, an `int32` sum of the bits
below (0 = a valid sample), from a few `isfinite` / range reductions, and each fault has one defined behaviour:

| bit | field | allowed | in jit |
|---|---|---|---|
| 1 `IMAGES` | `images` | finite, in [0, 1] (float pixels; 0-255 is a fault) | the sample's actions are NaN |
| 2 `INSTRUCTION` | `instruction` | token ids in [0, vocab_size) | the sample's actions are NaN |
| 4 `STATE` | `state` | finite | the sample's actions are NaN |
| 8 `PRIVILEGED` | `privileged` | finite | the sample's actions are NaN |
| 16 `TACTILE` | `tactile[fmt]` | finite | the sample's whole reading is zeroed (the eval's `zeros` touch mode): the gate sees no touch, the actions are finite |
| 32 `ACTIONS` | the output | finite | set when the sampled actions came out non-finite (NaN weights, or one of the faults above) |
| 64 `CONTACT` | `batch['contact']` | in [0, 1] | `loss`: the loss is NaN (training stops with `NonFiniteLoss`) |
| 128 `TARGETS` | `batch['actions']` | finite where `action_mask` > 0 (masked slots are ignored, NaN or not) | `loss`: NaN |
| 256 `ACTION_MASK` | `batch['action_mask']` | in [0, 1] | `loss`: NaN |

A sample's NaN actions never look like a plausible command: `envs_mjx` holds its last target on a non-finite
action and sets `info["nonfinite_action"]`. In `loss` any faulty sample makes the loss NaN.

`atvla_jax.policy`'s Python functions (`slow_stream`, `fast_stream`, `policy_apply`, eager `loss`) called with
concrete arrays raise `ObservationError` naming the field, the sample, the value and what is allowed; under
`jax.jit` they flag instead (`return_faults=True` returns the codes). `check(faults)` turns codes into a
`jax.experimental.checkify` error for debugging inside jit.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from atvla_jax.config import Config
from atvla_jax.observations import ObservationError

IMAGES, INSTRUCTION, STATE, PRIVILEGED, TACTILE, ACTIONS, CONTACT, TARGETS, ACTION_MASK = (1 << i for i in range(9))
NAMES = {IMAGES: "images", INSTRUCTION: "instruction", STATE: "state", PRIVILEGED: "privileged", TACTILE: "tactile",
         ACTIONS: "actions", CONTACT: "contact", TARGETS: "targets", ACTION_MASK: "action_mask"}
NAN_ACTIONS = IMAGES | INSTRUCTION | STATE | PRIVILEGED  # faults whose sample gets NaN actions (touch has a fallback)


class Rule(NamedTuple):
    """One checked field: its bit, its path in the input dict, what is allowed, and `bad(x, tree) -> bool [B, ...]`."""

    bit: int
    path: tuple[str, ...]
    allowed: str
    bad: Callable


def _nonfinite(x, tree):
    return ~jnp.isfinite(x)


def _outside_unit(x, tree):
    return ~((x >= 0) & (x <= 1))  # NaN is outside too


def slow_rules(cfg: Config, prefix: tuple[str, ...] = ()) -> list[Rule]:
    vocab = cfg.vocab_size
    return [Rule(IMAGES, (*prefix, "images"), "finite pixels in [0, 1]", _outside_unit),
            Rule(INSTRUCTION, (*prefix, "instruction"), f"token ids in [0, vocab_size={vocab})",
                 lambda x, tree: (x < 0) | (x >= vocab))]


def fast_rules(cfg: Config, prefix: tuple[str, ...] = ()) -> list[Rule]:
    rules = [Rule(STATE, (*prefix, "state"), "finite values", _nonfinite)]
    if cfg.privileged_dim:
        rules.append(Rule(PRIVILEGED, (*prefix, "privileged"), "finite values", _nonfinite))
    if cfg.uses_touch:
        rules.append(Rule(TACTILE, (*prefix, "tactile", cfg.tactile_format), "finite values", _nonfinite))
    return rules


def batch_rules(cfg: Config) -> list[Rule]:
    """The training batch's rules: slow and fast inputs, and the targets (docs/interfaces.md)."""
    def bad_targets(x, tree):
        return ~jnp.isfinite(x) & (tree["action_mask"][..., None] > 0)

    return [*slow_rules(cfg, ("slow",)), *fast_rules(cfg, ("fast",)),
            Rule(CONTACT, ("contact",), "labels in [0, 1]", _outside_unit),
            Rule(TARGETS, ("actions",), "finite values where action_mask > 0", bad_targets),
            Rule(ACTION_MASK, ("action_mask",), "weights in [0, 1]", _outside_unit)]


def _field(tree, path):
    for name in path:
        tree = tree[name]
    return tree


def faults(tree: dict, rules: list[Rule]) -> jax.Array:
    """Fault codes `[B] int32` of the inputs `tree` under `rules` (0 = valid)."""
    code = None
    for rule in rules:
        bad = rule.bad(_field(tree, rule.path), tree)
        hit = jnp.where(jnp.any(bad.reshape(bad.shape[0], -1), axis=1), rule.bit, 0).astype(jnp.int32)
        code = hit if code is None else code | hit
    return code


def slow_faults(obs_slow: dict, cfg: Config) -> jax.Array:
    return faults(obs_slow, slow_rules(cfg))


def fast_faults(obs_fast: dict, cfg: Config) -> jax.Array:
    return faults(obs_fast, fast_rules(cfg))


def batch_faults(batch: dict, cfg: Config) -> jax.Array:
    return faults(batch, batch_rules(cfg))


def zero_nonfinite(touch: jax.Array) -> jax.Array:
    """The tactile fallback: a sample whose reading holds a NaN or inf reads zero touch (`[B, P, ...]`)."""
    ok = jnp.all(jnp.isfinite(touch.reshape(touch.shape[0], -1)), axis=1)
    return jnp.where(ok.reshape((-1,) + (1,) * (touch.ndim - 1)), touch, jnp.zeros_like(touch))


def finish_actions(actions: jax.Array, code: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(actions with NaN for every sample with a `NAN_ACTIONS` fault, code + `ACTIONS` where they came out
    non-finite); actions `[B, H, A]`, code `[B]`."""
    code = code | jnp.where(jnp.all(jnp.isfinite(actions), axis=(1, 2)), 0, ACTIONS).astype(jnp.int32)
    return jnp.where((code & NAN_ACTIONS)[:, None, None] != 0, jnp.nan, actions).astype(actions.dtype), code


def names(code: int) -> list[str]:
    """The fault names of one code, e.g. 17 -> ["images", "tactile"]."""
    return [name for bit, name in NAMES.items() if int(code) & bit]


def is_traced(tree) -> bool:
    """Whether any leaf is a tracer (inside jit / grad / vmap), where values cannot be read."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(tree))


def _where(path: tuple[str, ...], root: str) -> str:
    return root + "".join(f"[{p!r}]" for p in path)


def raise_if_faulty(code, tree: dict, rules: list[Rule], root: str = "obs") -> None:
    """Raise `ObservationError` for the first bad value of every field flagged in `code` (host side, concrete arrays).

    Bits with no rule here (a SlowCache's slow-input faults, non-finite actions) are reported by name."""
    code = np.asarray(code)
    if not code.any():
        return
    lines = []
    for rule in rules:
        samples = np.flatnonzero(code & rule.bit)
        if not samples.size:
            continue
        x = np.asarray(_field(tree, rule.path))
        bad = np.asarray(rule.bad(x, jax.tree.map(np.asarray, tree)))
        at = tuple(int(i) for i in np.argwhere(bad[samples[0]])[0])
        lines.append(f"{_where(rule.path, root)}: sample {int(samples[0])} holds {x[samples[0]][at].item()!r} at "
                     f"{list(at)} (allowed: {rule.allowed}); faulty samples: {samples.tolist()[:16]}")
    covered = sum(rule.bit for rule in rules)
    for bit, name in NAMES.items():
        flagged = code & bit & ~covered
        if bit == ACTIONS:  # only where no input fault explains them
            flagged = flagged * ((code & NAN_ACTIONS) == 0)
        samples = np.flatnonzero(flagged)
        if samples.size:
            why = ("the SlowCache was made from bad slow inputs (images or instruction)" if bit & (IMAGES | INSTRUCTION)
                   else "the sampled actions are not finite (non-finite weights?)" if bit == ACTIONS else "bad values")
            lines.append(f"{name}: samples {samples.tolist()[:16]}: {why}")
    raise ObservationError("bad input values (atvla_jax.input_faults):\n  " + "\n  ".join(lines))


def check(code: jax.Array) -> None:
    """A `jax.experimental.checkify` check that every sample is valid: wrap the jitted caller in
    `checkify.checkify` and call `err.throw()` to raise on a fault (a debugging option; eager, it raises at once)."""
    from jax.experimental import checkify
    checkify.check(jnp.all(code == 0), "input faults (atvla_jax.input_faults bits) per sample: {code}", code=code)
