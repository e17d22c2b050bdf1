"""Text instructions: a fixed word vocabulary and templates built from the command and speed limit.

The policy reads the instruction T_t as word ids (``Sample.instruction``); ``decode`` turns them back
into the sentence, e.g. "turn left at the junction speed limit 40 km/h".
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

WORDS: tuple[str, ...] = ("<pad>", "turn", "left", "right", "at", "the", "junction", "go", "straight",
                          "through", "follow", "lane", "drive", "on", "speed", "limit", "30", "40", "50",
                          "60", "km/h")
WORD_ID = {w: i for i, w in enumerate(WORDS)}
MAX_WORDS = 10

_COMMAND_PHRASES = (  # indexed by schema.COMMANDS: left, straight, right, unknown
    "turn left at the junction",
    "follow the lane",
    "turn right at the junction",
    "drive on",
)
_JUNCTION_STRAIGHT = "go straight through the junction"


def _ids(sentence: str) -> list[int]:
  return [WORD_ID[w] for w in sentence.split()]


def _table() -> np.ndarray:
  """[5 phrases, 4 speeds, MAX_WORDS] word ids (phrase 4 is straight through a junction)."""
  phrases = list(_COMMAND_PHRASES) + [_JUNCTION_STRAIGHT]
  out = np.zeros((len(phrases), 4, MAX_WORDS), np.int32)
  for p, phrase in enumerate(phrases):
    for k, kmh in enumerate(("30", "40", "50", "60")):
      ids = _ids(f"{phrase} speed limit {kmh} km/h")
      assert len(ids) <= MAX_WORDS, phrase
      out[p, k, : len(ids)] = ids
  return out


_TABLE = _table()


def instruction(command: jax.Array, speed_limit: jax.Array, at_junction: jax.Array) -> jax.Array:
  """Word ids [MAX_WORDS] for a command (schema.COMMANDS index) and speed limit in m/s."""
  phrase = jnp.where(at_junction & (command == 1), 4, command)
  kmh = jnp.clip(jnp.round(speed_limit * 3.6 / 10.0) - 3, 0, 3).astype(jnp.int32)
  return jnp.asarray(_TABLE)[phrase, kmh]


def decode(ids) -> str:
  """The sentence of word ids (padding dropped)."""
  return " ".join(WORDS[int(i)] for i in np.asarray(ids) if int(i) != 0)
