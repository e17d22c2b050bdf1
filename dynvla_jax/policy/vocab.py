"""The policy's vocabulary layout and the Dynamics-CoT sequence format (DynVLA Sec. 3.2, App. B).

One ``Vocab`` object is shared by data building (``targets``), decoding (``allowed_next``) and format
checking (``parse``), so the three can never disagree. Global ids, in order:

    specials      PAD BOS EOS BOD EOD BOA EOA                      7 ids
    words         the world's instruction words (world.text)       len(text.WORDS)
    dynamics      the Dynamics Tokenizer's ids (ego codebook, then env codebook)   M_ego + M_env
    actions       FAST ids (the paper gives the last 2048 ids of the vocabulary to FAST)

The generated sequence y for a prediction horizon K (``horizon``, paper default 2):

    K > 0:  [BOD, D_t .. D_{t+K-1}, EOD, BOA, A_1 .. A_n, EOA]      D_* = 8 dynamics tokens each
    K = 0:  [BOA, A_1 .. A_n, EOA]                                   the "w/o CoT" model

Within each D_* the slots follow the tokenizer's ``token_range``: slots 0..N_ego-1 hold ego ids and the
rest env ids (with decoupling off every slot may hold any of the M_ego + M_env ids). y is padded with
PAD to ``max_len``; a sequence longer than ``max_len`` (no EOA in time) is malformed.

Exact-length actions: FAST decodes only when the BPE tokens hold exactly 8 * D symbols in total. The
``allowed_next`` mask can enforce that (the constrained decoder tracks the symbols still to emit), so a
constrained sequence always decodes; an unconstrained one is checked by ``parse`` + the FAST decoder.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

SPECIALS: tuple[str, ...] = ("<pad>", "<bos>", "<eos>", "<bod>", "<eod>", "<boa>", "<eoa>")
PAD, BOS, EOS, BOD, EOD, BOA, EOA = range(len(SPECIALS))


def symbol_table(size: int, action_offset: int, action_symbols: tuple[int, ...]) -> np.ndarray:
  """int32 [size]: the FAST symbols of each global id, ``action_symbols`` from ``action_offset`` on."""
  out = np.zeros(size, np.int32)
  out[action_offset:action_offset + len(action_symbols)] = np.asarray(action_symbols, np.int32)
  return out


@dataclasses.dataclass(frozen=True)
class Vocab:
  """Id ranges of the policy vocabulary and the target format for one horizon K."""

  num_words: int  # instruction words (len(world.text.WORDS))
  dyn_low: tuple[int, ...]  # per dynamics slot (N = N_ego + N_env slots): [low, high) tokenizer ids
  dyn_high: tuple[int, ...]
  num_dynamics: int  # tokenizer vocabulary M_ego + M_env
  num_actions: int  # FAST vocabulary size
  action_symbols: tuple[int, ...]  # symbols held by each FAST id (len num_actions; 0 = unused id)
  num_symbols: int  # symbols of one trajectory (8 * D)
  horizon: int = 2  # K, dynamics steps in the CoT (0 = no CoT)
  max_actions: int = 0  # cap on action tokens (0 = num_symbols, the most FAST can need)

  def __post_init__(self):
    n = len(self.dyn_low)
    if n < 1 or len(self.dyn_high) != n:
      raise ValueError(f"Vocab.dyn_low/dyn_high: expected two equal-length non-empty tuples, got "
                       f"{self.dyn_low} and {self.dyn_high}")
    if any(not 0 <= lo < hi <= self.num_dynamics for lo, hi in zip(self.dyn_low, self.dyn_high)):
      raise ValueError(f"Vocab.dyn_low/dyn_high: expected 0 <= low < high <= {self.num_dynamics}, got "
                       f"{list(zip(self.dyn_low, self.dyn_high))}")
    if not isinstance(self.horizon, int) or not 0 <= self.horizon <= 8:
      raise ValueError(f"Vocab.horizon: expected an int in [0, 8], got {self.horizon!r}")
    if len(self.action_symbols) != self.num_actions:
      raise ValueError(f"Vocab.action_symbols: expected {self.num_actions} entries, got "
                       f"{len(self.action_symbols)}")
    if self.max_actions < 0:
      raise ValueError(f"Vocab.max_actions: expected an int >= 0, got {self.max_actions!r}")

  @classmethod
  def create(cls, tokenizer_config: Any, fast_tokenizer: Any, num_words: int, horizon: int,
             max_actions: int = 0) -> "Vocab":
    """The layout for a Dynamics Tokenizer config and a fitted ``FastTokenizer``."""
    low, high = tokenizer_config.token_range()
    symbols = np.zeros(fast_tokenizer.vocab_size, np.int64)
    symbols[:fast_tokenizer.num_tokens] = fast_tokenizer.token_lengths
    return cls(num_words=int(num_words), dyn_low=tuple(int(x) for x in low),
               dyn_high=tuple(int(x) for x in high), num_dynamics=int(tokenizer_config.vocab_size),
               num_actions=int(fast_tokenizer.vocab_size),
               action_symbols=tuple(int(x) for x in symbols),
               num_symbols=int(fast_tokenizer.config.num_symbols), horizon=horizon, max_actions=max_actions)

  def with_horizon(self, horizon: int) -> "Vocab":
    return dataclasses.replace(self, horizon=horizon)

  # Id ranges -----------------------------------------------------------------------------------------
  @property
  def word_offset(self) -> int:
    return len(SPECIALS)

  @property
  def dyn_offset(self) -> int:
    return self.word_offset + self.num_words

  @property
  def action_offset(self) -> int:
    return self.dyn_offset + self.num_dynamics

  @property
  def size(self) -> int:
    """Total vocabulary (the policy's embedding rows and logits)."""
    return self.action_offset + self.num_actions

  @property
  def tokens_per_step(self) -> int:
    """Dynamics tokens per frame pair (N_ego + N_env = 8)."""
    return len(self.dyn_low)

  @property
  def num_dyn_tokens(self) -> int:
    """Dynamics tokens in the CoT: K * 8."""
    return self.horizon * self.tokens_per_step

  @property
  def action_start(self) -> int:
    """Position of the first action token in y (after BOA)."""
    return self.num_dyn_tokens + 3 if self.horizon else 1

  @property
  def action_cap(self) -> int:
    return self.max_actions or self.num_symbols

  @property
  def max_len(self) -> int:
    """Longest well-formed y: the dynamics segment, BOA, the action cap and EOA."""
    return self.action_start + self.action_cap + 1

  def symbols_per_id(self) -> np.ndarray:
    """int32 [size]: FAST symbols held by each global id (0 for every non-action id)."""
    return symbol_table(self.size, self.action_offset, self.action_symbols)

  # Building targets (host, numpy) -----------------------------------------------------------------------
  def cot_prefix(self, dynamics: np.ndarray) -> np.ndarray:
    """The dynamics segment [BOD, D_t .. D_{t+K-1}, EOD] of the given tokenizer ids [B, >= K * 8] as
    int32 ids [B, K * 8 + 2]: a CoT to hand ``Planner.plan(..., prefix=...)``. Needs K > 0."""
    dynamics = np.asarray(dynamics)
    k = self.num_dyn_tokens
    if not self.horizon:
      raise ValueError("cot_prefix: this vocabulary has no dynamics segment (K = 0)")
    if dynamics.ndim != 2 or dynamics.shape[1] < k:
      raise ValueError(f"dynamics: expected shape [B, >= {k}], got {list(dynamics.shape)}")
    d = dynamics[:, :k]
    slot = np.arange(k) % self.tokens_per_step
    if np.any(d < np.asarray(self.dyn_low)[slot]) or np.any(d >= np.asarray(self.dyn_high)[slot]):
      raise ValueError("dynamics: expected each slot's ids inside the tokenizer's token_range")
    b = d.shape[0]
    return np.concatenate([np.full((b, 1), BOD), d + self.dyn_offset, np.full((b, 1), EOD)], 1).astype(np.int32)

  def targets(self, dynamics: np.ndarray, actions: np.ndarray, lengths: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Targets y [B, max_len] int32 (PAD after EOA) and segment ids [B, max_len] int8.

    Args:
      dynamics: tokenizer ids [B, >= K * 8] (D_t, D_{t+1}, ... concatenated); the first K * 8 are used.
      actions: FAST ids [B, W] (padded), lengths [B] (each in 1 .. action cap).

    Segments: 0 padding, 1 the dynamics segment (BOD .. EOD), 2 the action segment (BOA .. EOA).
    """
    dynamics, actions, lengths = np.asarray(dynamics), np.asarray(actions), np.asarray(lengths)
    b = actions.shape[0]
    if dynamics.ndim != 2 or dynamics.shape[0] != b or dynamics.shape[1] < self.num_dyn_tokens:
      raise ValueError(f"dynamics: expected shape [{b}, >= {self.num_dyn_tokens}], got {list(dynamics.shape)}")
    if lengths.shape != (b,) or np.any(lengths < 1) or np.any(lengths > min(self.action_cap, actions.shape[1])):
      raise ValueError(f"lengths: expected [{b}] ints in [1, {self.action_cap}], got shape "
                       f"{list(lengths.shape)} range [{lengths.min(initial=0)}, {lengths.max(initial=0)}]")
    y = np.full((b, self.max_len), PAD, np.int32)
    seg = np.zeros((b, self.max_len), np.int8)
    k = self.num_dyn_tokens
    if self.horizon:
      y[:, :k + 2], y[:, k + 2] = self.cot_prefix(dynamics), BOA
      seg[:, :k + 2] = 1
    else:
      y[:, 0] = BOA
    a0 = self.action_start
    pos = np.arange(self.max_len)[None]
    rel = pos - a0
    in_act = (rel >= 0) & (rel < lengths[:, None])
    safe = np.clip(rel, 0, actions.shape[1] - 1)
    vals = np.take_along_axis(actions, np.broadcast_to(safe, (b, self.max_len)), axis=1)
    if np.any((vals < 0) & in_act) or np.any((vals >= self.num_actions) & in_act):
      raise ValueError(f"actions: expected FAST ids in [0, {self.num_actions})")
    y = np.where(in_act, vals + self.action_offset, y)
    y[np.arange(b), a0 + lengths] = EOA
    seg[(pos >= a0 - 1) & (pos <= a0 + lengths[:, None])] = 2
    return y.astype(np.int32), seg

  # Format (JAX, traceable) ---------------------------------------------------------------------------
  def slot_windows(self) -> tuple[np.ndarray, np.ndarray]:
    """Per position of y: the [low, high) global-id window of a fixed-kind position (-1 = free)."""
    lo = np.full(self.max_len, -1, np.int64)
    hi = np.full(self.max_len, -1, np.int64)
    if self.horizon:
      k = self.num_dyn_tokens
      lo[0], hi[0] = BOD, BOD + 1
      slot = np.arange(k) % self.tokens_per_step
      lo[1:k + 1] = np.asarray(self.dyn_low)[slot] + self.dyn_offset
      hi[1:k + 1] = np.asarray(self.dyn_high)[slot] + self.dyn_offset
      lo[k + 1], hi[k + 1] = EOD, EOD + 1
      lo[k + 2], hi[k + 2] = BOA, BOA + 1
    else:
      lo[0], hi[0] = BOA, BOA + 1
    return lo, hi

  def allowed_next(self, position: jax.Array, remaining: jax.Array) -> jax.Array:
    """Bool [B, size]: the ids the format admits at ``position`` (int []) of y.

    ``remaining`` [B] holds the FAST symbols still to emit (``num_symbols`` at the first action
    position): an action id is admitted only if it fits, EOA only when none remain (or at the cap, so
    that a sequence always ends), PAD once the sequence is over.
    """
    lo_t, hi_t = self.slot_windows()
    ids = jnp.arange(self.size)
    lo = jnp.asarray(lo_t)[jnp.minimum(position, self.max_len - 1)]
    hi = jnp.asarray(hi_t)[jnp.minimum(position, self.max_len - 1)]
    fixed = (ids >= lo) & (ids < hi)  # [size]
    sym = jnp.asarray(self.symbols_per_id())[None]  # [1, size] symbols per global id (0 outside the action range)
    fits = (sym >= 1) & (sym <= remaining[:, None])
    n_act = position - self.action_start  # action tokens already emitted at this position
    act_ok = fits & (n_act < self.action_cap)
    eoa_ok = (ids == EOA)[None] & ((remaining[:, None] == 0) | (n_act >= self.action_cap)) & (n_act >= 1)
    in_actions = position >= self.action_start
    return jnp.where(in_actions, act_ok | eoa_ok, fixed[None])

  def parse(self, y: jax.Array) -> dict[str, jax.Array]:
    """Check generated sequences y [..., L] (L <= max_len, PAD-free prefix up to EOA) against the format.

    Returns {"valid_format" bool [...], "dynamics" int32 [..., K * 8] tokenizer ids (0 where malformed),
    "actions" int32 [..., action cap] FAST ids (-1 padded), "num_actions" int32 [...]}. A sequence is
    well formed when its fixed positions hold their kinds (BOD, dynamics ids of each slot's range, EOD,
    BOA), then 1 .. cap action ids, then EOA.
    """
    y = jnp.asarray(y, jnp.int32)
    length = y.shape[-1]
    if length > self.max_len:
      raise ValueError(f"y: expected at most max_len={self.max_len} tokens, got {length}")
    lo_t, hi_t = self.slot_windows()
    lo, hi = jnp.asarray(lo_t[:length]), jnp.asarray(hi_t[:length])
    a0 = self.action_start
    fixed_ok = jnp.all(jnp.where(lo >= 0, (y >= lo) & (y < hi), True), axis=-1) if length >= a0 else \
        jnp.zeros(y.shape[:-1], bool)
    pos = jnp.arange(length)
    is_eoa = (y == EOA) & (pos >= a0)
    has_eoa = jnp.any(is_eoa, axis=-1)
    first_eoa = jnp.where(has_eoa, jnp.argmax(is_eoa, axis=-1), length)
    n = first_eoa - a0
    in_act = (pos >= a0) & (pos < first_eoa[..., None])
    is_action = (y >= self.action_offset) & (y < self.size)
    actions_ok = jnp.all(jnp.where(in_act, is_action, True), axis=-1)
    valid = fixed_ok & has_eoa & actions_ok & (n >= 1) & (n <= self.action_cap)
    cap = self.action_cap
    idx = jnp.clip(a0 + jnp.arange(cap), 0, length - 1)
    acts = jnp.take(y, idx, axis=-1) - self.action_offset
    acts = jnp.where((jnp.arange(cap) < n[..., None]) & valid[..., None], acts, -1)
    k = self.num_dyn_tokens
    if k:
      dyn = jnp.take(y, jnp.clip(1 + jnp.arange(k), 0, length - 1), axis=-1) - self.dyn_offset
      dyn = jnp.where(valid[..., None], dyn, 0)
    else:
      dyn = jnp.zeros(y.shape[:-1] + (0,), jnp.int32)
    return {"valid_format": valid, "dynamics": dyn.astype(jnp.int32), "actions": acts.astype(jnp.int32),
            "num_actions": jnp.where(valid, n, 0).astype(jnp.int32)}

  def to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)

  @classmethod
  def from_dict(cls, d: dict[str, Any]) -> "Vocab":
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
