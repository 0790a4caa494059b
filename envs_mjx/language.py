"""Instruction templates for the six tasks and a small deterministic tokenizer.

Each task's instruction names its target by colour (and type), so distractors force grounding.
A task builds its full, finite list of sentences with `sentences(task, **slots)`; an episode's
instruction is an index into that list, and the env turns it into tokens from a static table.

Tokenizer: ids 0 = pad, 1 = bos, 2 = eos, 3..258 = bytes 0..255 (fallback for words outside the
vocabulary), then the word vocabulary: the sorted set of words in all templates and slot values.
It is fully determined by this file; `to_dict()` / `from_dict()` round-trip it for checkpoints.
"""
from __future__ import annotations

import itertools
import re

import numpy as np

MAX_TOKENS = 16

# Colour names shared by tasks (RGB in [0, 1]); tasks pick targets and distractors from these.
COLOURS = {
    "red": (0.85, 0.15, 0.12),
    "green": (0.15, 0.7, 0.2),
    "blue": (0.15, 0.3, 0.9),
    "yellow": (0.95, 0.85, 0.1),
    "purple": (0.6, 0.2, 0.75),
    "orange": (0.95, 0.5, 0.1),
}
COLOUR_NAMES = tuple(COLOURS)

TEMPLATES = {
    "stamp": ("stamp inside the {colour} square", "press the stamp on the {colour} square and put it back"),
    "pick_place": ("pick the {colour} {object} and place it on the {target} plate",
                   "put the {colour} {object} on the {target} plate"),
    "open_drawer": ("open the {colour} drawer", "pull the {colour} drawer open"),
    "wipe_vase": ("wipe the {colour} vase", "clean the {colour} vase with the sponge"),
    "unscrew_lid": ("unscrew the lid of the {colour} jar", "open the {colour} jar"),
    "unzip_bag": ("unzip the {colour} bag", "open the zipper of the {colour} bag"),
}
OBJECTS = ("cube", "ball", "bar", "carrot", "block")

_WORD = re.compile(r"[a-z]+")


def _words_of(text: str) -> list[str]:
  return _WORD.findall(text.lower())


def _default_words() -> list[str]:
  words = set(COLOUR_NAMES) | set(OBJECTS)
  for ts in TEMPLATES.values():
    for t in ts:
      words |= set(_words_of(re.sub(r"\{\w+\}", " ", t)))
  return sorted(words)


def sentences(task: str, **slots) -> tuple[str, ...]:
  """Every instruction of `task`: each template filled with every combination of slot values.

  Order: template-major, then slots in the order given (`itertools.product`), so an index is
  `template * prod(len(v)) + ravel_multi_index(slot indices)`; see `sentence_index`.
  """
  out = []
  names = list(slots)
  for t in TEMPLATES[task]:
    for combo in itertools.product(*(slots[n] for n in names)):
      out.append(t.format(**dict(zip(names, combo))))
  return tuple(out)


def sentence_index(template, slot_indices, slot_sizes):
  """The index into `sentences(...)` (works on jax or numpy ints)."""
  idx = template
  for i, n in zip(slot_indices, slot_sizes):
    idx = idx * n + i
  return idx


class Tokenizer:
  """Word vocabulary + byte fallback; deterministic; `encode(text) -> [MAX_TOKENS] int32`."""

  PAD, BOS, EOS, BYTE0 = 0, 1, 2, 3

  def __init__(self, words=None, max_tokens: int = MAX_TOKENS):
    self.words = list(words) if words is not None else _default_words()
    self.max_tokens = max_tokens
    self.word0 = self.BYTE0 + 256
    self.index = {w: self.word0 + i for i, w in enumerate(self.words)}

  @property
  def vocab_size(self) -> int:
    return self.word0 + len(self.words)

  def encode(self, text: str) -> np.ndarray:
    ids = [self.BOS]
    for w in text.lower().split():
      w = w.strip(".,!?")
      if w in self.index:
        ids.append(self.index[w])
      else:
        ids.extend(self.BYTE0 + b for b in w.encode("utf-8"))
    ids.append(self.EOS)
    ids = ids[: self.max_tokens]
    return np.array(ids + [self.PAD] * (self.max_tokens - len(ids)), np.int32)

  def decode(self, ids) -> str:
    out, buf = [], bytearray()
    for i in np.asarray(ids).tolist():
      if self.BYTE0 <= i < self.word0:
        buf.append(i - self.BYTE0)
        continue
      if buf:
        out.append(buf.decode("utf-8", "replace"))
        buf = bytearray()
      if i >= self.word0:
        out.append(self.words[i - self.word0])
    if buf:
      out.append(buf.decode("utf-8", "replace"))
    return " ".join(out)

  def to_dict(self) -> dict:
    return {"kind": "word+byte", "words": list(self.words), "max_tokens": self.max_tokens,
            "pad": self.PAD, "bos": self.BOS, "eos": self.EOS, "byte0": self.BYTE0}

  @classmethod
  def from_dict(cls, d: dict) -> "Tokenizer":
    return cls(words=d["words"], max_tokens=d["max_tokens"])


def tokenizer() -> Tokenizer:
  """The project's tokenizer (the same for every task)."""
  return Tokenizer()
