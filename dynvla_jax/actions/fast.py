"""FAST action tokenizer for 8-pose ego trajectories (DynVLA Sec. 3.2 and App. B; Pertsch et al. 2025).

DynVLA (seeds/000_4e724676378177d8.txt) writes the plan as FAST action tokens after the Dynamics CoT
and gives them the last 2048 ids of the vocabulary. FAST ("Efficient Action Tokenization for
Vision-Language-Action Models", Pertsch et al. 2025) compresses an action chunk [T, D] as

  1. per-dimension robust normalization: the 1st / 99th percentile of the training data -> -1 / +1;
  2. DCT-II along time with orthonormal scaling;
  3. multiply by ``scale`` (FAST default 10) and round half to even;
  4. flatten row-major over [frequency, dimension] (every dimension's lowest frequency first), subtract
     the minimum integer seen in training, map each integer to one unicode symbol;
  5. byte-pair encoding over those symbol strings, trained with HuggingFace ``tokenizers`` (no
     pre-tokenizer, so a trajectory is one "word"; min frequency 2; every symbol of the alphabet is a
     token of its own, so any trajectory is encodable). ``FastConfig.bpe=False`` skips this step: one
     token per symbol, 8 * D tokens per trajectory (the FAST paper's "without BPE" variant).

Decoding inverts every step. It never raises: an empty, truncated, over-long or out-of-range sequence
(anything that does not yield exactly T * D integers) decodes to the fallback trajectory, all zeros,
which means "stand still at the current pose", with a validity flag of ``False``. The public FAST
implementation also returns zeros on a decode error.

What is encoded (``FastConfig.representation``), with heading handling:
  * ``absolute``:    the poses (x, y, heading) as given, D = 3.
  * ``absolute_xy``: (x, y) only, D = 2; heading is rebuilt from the path (below).
  * ``delta``:       per-step differences (dx, dy, dheading) from the previous pose (the first from the
                     origin), D = 3; decoding sums them. The default.
  * ``delta_xy``:    per-step (dx, dy), D = 2; heading from the path.
"From the path": the rear axle of a kinematic car moves along its heading (no lateral slip), so each
pose's heading is the tangent of the polyline origin, p_1, .., p_8: the two chord directions around
it interpolated by chord length (exact on a circular arc with equal spacing; the last pose
extrapolates the last two chords). Chords shorter than ``min_chord`` (a car standing or creeping)
or pointing backwards keep the previous direction, starting from the heading 0 at t.

Standing still (all channels 0) round-trips exactly: ``fit`` nudges each dimension's normalization
centre by less than half a rounding step so that 0 lands on the integer grid (a constant signal only
has a DC coefficient, sqrt(T) * scale * z0); otherwise a car waiting at a red light would decode as
creeping forward by ~0.3 m.

Measurement (world ``small`` preset: 4096 train / 1024 test trajectories, vocab 1024; ``python -m
experiments.fast --preset small --workdir D --compare``, D/summary.json "representations"; the world
was still being tuned when this was measured, rerun to refresh). Mean BPE tokens per test trajectory
at round-trip ADE = 0.1 m (log-log interpolation between scales 5..80) and the heading error at
scale 10:
    representation   tokens @ ADE 0.1 m   heading MAE / max at scale 10
    absolute         8.27                 0.010 / 0.092 rad
    absolute_xy      6.00                 0.032 / 2.704 rad
    delta            6.57                 0.007 / 0.068 rad
    delta_xy         4.87                 0.010 / 1.434 rad
Deltas beat absolute poses (per-step motion spans ~4 m instead of ~60 m, so a rounding step is
finer). Dropping heading saves ~1.7 tokens more, but the path-derived heading breaks down where the
car creeps or stops, e.g. inside a turn: a chord not much longer than its own quantization noise
points anywhere (up to 1.4 rad off, against <= 0.07 rad with heading encoded). A 0.5 rad heading
blip over 0.5 s is already a 1 rad/s yaw rate, beyond the PDM comfort bound of 0.95 rad/s. So the
default is ``delta``: the fewest tokens at equal ADE among the representations whose heading error
stays below 0.1 rad (summary.json "recommended"). The tiny preset (512 / 64, vocab 512) ranks them
the same way (delta 7.11, delta_xy 5.31 tokens at 0.1 m; the absolute ones do not reach 0.1 m below
scale 80, whose alphabet exceeds that vocabulary).

Precision note: with T = 8 and [-1, 1] normalization, a DCT coefficient spans only about
2 * sqrt(8) * scale levels (57 at scale 10), so the rounding step of the dominant "progress"
coefficient is ~1/57 of the data's range. This, not BPE, sets the round-trip error; ``scale`` trades
it for tokens. At FAST's default scale 10 the world gives ADE ~0.20 m with ~4.6 tokens (max 14);
ADE 0.1 m needs scale ~20 (~6.6 tokens, max 17), still far below the 24 of naive binning.

Per-dimension steps (``FastConfig.dim_scale``, not in FAST): the normalization range of a dimension is
set by its extremes, for the heading change the turns (~0.34 rad per 0.5 s step at the 99th
percentile), so at scale 5 one step of its DC coefficient is a 0.19 rad change of the 4 s heading,
coarser than the heading a lane-keeping plan on a gentle curve needs (0.2-0.4 rad). ``dim_scale``
multiplies ``scale`` per dimension, refining one dimension's step and leaving the others' integers
unchanged; without BPE the number of tokens stays 8 * D and only the alphabet can grow.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from typing import Any

import numpy as np
from tokenizers import Tokenizer, models, trainers

from dynvla_jax import checks
from dynvla_jax import files

HORIZON = 8  # poses per trajectory (NAVSIM: 8 poses at 0.5 s)
POSE_DIM = 3  # (x, y, heading)
REPRESENTATIONS: tuple[str, ...] = ("absolute", "absolute_xy", "delta", "delta_xy")
# Integers are mapped to code points of the Unicode private-use area: never whitespace, never a
# control character, never changed by any normalizer, and 6400 of them (far beyond any alphabet here).
_SYMBOL_BASE = 0xE000
_SYMBOL_LIMIT = 6400
_FORMAT_VERSION = 1
BPE_FILE = "fast_bpe.json"
META_FILE = "fast_tokenizer.json"


_check = checks.checker("FastConfig")


@dataclasses.dataclass(frozen=True)
class FastConfig:
  """Knobs of the FAST tokenizer; the fitted statistics live in ``FastTokenizer``, not here."""

  representation: str = "delta"  # what is encoded; see the module docstring and REPRESENTATIONS
  scale: float = 10.0  # DCT coefficients are multiplied by this before rounding (FAST default 10)
  vocab_size: int = 2048  # V: BPE vocabulary incl. the alphabet; every id is in [0, V) (paper: 2048)
  quantile_low: float = 0.01  # normalization maps this training quantile of each dimension to -1 ..
  quantile_high: float = 0.99  # .. and this one to +1 (FAST: 1st / 99th percentile)
  min_frequency: int = 2  # BPE merges a pair only if it occurs at least this often (FAST: 2)
  alphabet_margin: float = 0.1  # the alphabet spans the training integers widened by this share of
  # their range on each side, so test coefficients slightly beyond the training range stay exact
  min_halfrange: float = 1e-3  # floor on (q_high - q_low) / 2: a constant dimension must not divide by 0
  min_chord: float = 0.25  # m; shorter chords keep the previous heading (xy representations only)
  # Step 5 on / off. False: no merges, every DCT symbol is a token of its own (T * D tokens per
  # trajectory, ids = the alphabet, at most ``vocab_size``); the FAST paper's "without BPE" ablation.
  bpe: bool = True
  # Per-dimension multipliers of ``scale`` (empty: 1 for each of the D dimensions). FAST has one scale;
  # a dimension whose 1st-99th percentile range is set by rare large values (the heading change, set by
  # the turns) then gets a coarse step where most of the data lies (lane keeping on a curve). Its own
  # multiplier refines that step without touching the other dimensions' (see the module docstring).
  dim_scale: tuple[float, ...] = ()

  def __post_init__(self):
    if isinstance(self.dim_scale, (list, tuple)) and all(isinstance(v, (int, float)) for v in self.dim_scale):
      # JSON lists and int tuples from the command line; anything else is left for the check below
      object.__setattr__(self, "dim_scale", tuple(float(v) for v in self.dim_scale))
    _check(self.representation in REPRESENTATIONS, "representation", f"one of {REPRESENTATIONS}",
           self.representation)
    _check(isinstance(self.scale, (int, float)) and 0.1 <= self.scale <= 1000.0, "scale",
           "a number in [0.1, 1000]", self.scale)
    _check(isinstance(self.vocab_size, int) and 16 <= self.vocab_size <= _SYMBOL_LIMIT, "vocab_size",
           f"an int in [16, {_SYMBOL_LIMIT}]", self.vocab_size)
    _check(isinstance(self.quantile_low, (int, float)) and 0.0 <= self.quantile_low < 0.5,
           "quantile_low", "a number in [0, 0.5)", self.quantile_low)
    _check(isinstance(self.quantile_high, (int, float)) and 0.5 < self.quantile_high <= 1.0,
           "quantile_high", "a number in (0.5, 1]", self.quantile_high)
    _check(isinstance(self.min_frequency, int) and 1 <= self.min_frequency <= 1000, "min_frequency",
           "an int in [1, 1000]", self.min_frequency)
    _check(isinstance(self.alphabet_margin, (int, float)) and 0.0 <= self.alphabet_margin <= 4.0,
           "alphabet_margin", "a number in [0, 4]", self.alphabet_margin)
    _check(isinstance(self.min_halfrange, (int, float)) and 0.0 < self.min_halfrange <= 1.0,
           "min_halfrange", "a number in (0, 1]", self.min_halfrange)
    _check(isinstance(self.min_chord, (int, float)) and 0.0 <= self.min_chord <= 5.0, "min_chord",
           "a number in [0, 5] (m)", self.min_chord)
    _check(isinstance(self.bpe, bool), "bpe", "a bool", self.bpe)
    _check(isinstance(self.dim_scale, tuple) and len(self.dim_scale) in (0, self.dims)
           and all(isinstance(v, float) and 0.01 <= v <= 100.0 for v in self.dim_scale), "dim_scale",
           f"() or {self.dims} numbers in [0.01, 100] (one per dimension of {self.representation!r})",
           self.dim_scale)

  @property
  def dims(self) -> int:
    """D: channels encoded per pose."""
    return 2 if self.representation.endswith("_xy") else 3

  @property
  def scales(self) -> np.ndarray:
    """float64 [D]: the factor each dimension's DCT coefficients are multiplied by before rounding."""
    return self.scale * (np.asarray(self.dim_scale, np.float64) if self.dim_scale else np.ones(self.dims))

  @property
  def num_symbols(self) -> int:
    """T * D: integers per trajectory, and the longest possible token sequence."""
    return HORIZON * self.dims

  def create(self, trajectories: Any) -> "FastTokenizer":
    """The tokenizer this config fits on ``trajectories`` [N, 8, 3] (same as ``fit``)."""
    return fit(trajectories, self)

  def replace(self, **overrides: Any) -> "FastConfig":
    """A copy with some fields changed; an unknown field is a ValueError naming the valid ones."""
    valid = {f.name for f in dataclasses.fields(self)}
    unknown = sorted(set(overrides) - valid)
    if unknown:
      raise ValueError(f"unknown FastConfig field(s) {unknown}; valid fields: {sorted(valid)}")
    return dataclasses.replace(self, **overrides)

  def to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)


_PRESETS: dict[str, FastConfig] = {
    # Unit tests and the tiny world (512 training trajectories): a small vocabulary, or BPE would learn
    # merges that only its training set uses.
    "tiny": FastConfig(vocab_size=512),
    "small": FastConfig(vocab_size=1024),
    "base": FastConfig(vocab_size=2048),
    # The paper: 2048 action ids.
    "paper": FastConfig(vocab_size=2048),
}
assert len(set(_PRESETS)) == len(_PRESETS)
PRESETS: tuple[str, ...] = tuple(_PRESETS)


def get_config(preset: str, **overrides: Any) -> FastConfig:
  """The named preset, with optional field overrides."""
  if preset not in _PRESETS:
    raise ValueError(f"preset: expected one of {PRESETS}, got {preset!r}")
  cfg = _PRESETS[preset]
  return cfg.replace(**overrides) if overrides else cfg


# ------------------------------------------------------------------------------------------------
# The invertible numeric part: representation, normalization, DCT.
# ------------------------------------------------------------------------------------------------


def dct_matrix(n: int = HORIZON) -> np.ndarray:
  """Orthonormal DCT-II matrix M [n, n] (float64): coefficients = M @ signal, signal = M.T @ coefficients.

  Equal to ``scipy.fft.dct(np.eye(n), norm="ortho", axis=0)``; an explicit matrix keeps numpy the only
  dependency and makes the inverse (DCT-III) its transpose.
  """
  k = np.arange(n)[:, None]
  t = np.arange(n)[None, :]
  m = np.sqrt(2.0 / n) * np.cos(np.pi * (2 * t + 1) * k / (2 * n))
  m[0] /= np.sqrt(2.0)
  return m


_DCT = dct_matrix(HORIZON)


def to_representation(traj: np.ndarray, representation: str) -> np.ndarray:
  """Trajectories [B, 8, 3] -> the encoded channels [B, 8, D] (float64)."""
  traj = np.asarray(traj, np.float64)
  if representation.startswith("delta"):
    prev = np.concatenate([np.zeros_like(traj[:, :1]), traj[:, :-1]], axis=1)
    traj = traj - prev
  return traj[..., :2] if representation.endswith("_xy") else traj


def heading_from_path(xy: np.ndarray, min_chord: float) -> np.ndarray:
  """Rear-axle headings [B, 8] along the polyline origin -> xy[:, 0] -> .. -> xy[:, 7] (xy [B, 8, 2]).

  See the module docstring; ``min_chord`` is in metres.
  """
  pts = np.concatenate([np.zeros_like(xy[:, :1]), xy], axis=1)  # [B, 9, 2], the origin first
  chord = np.diff(pts, axis=1)  # [B, 8, 2]: chord j ends at pose j
  length = np.linalg.norm(chord, axis=-1)
  angle = np.arctan2(chord[..., 1], chord[..., 0])
  # A car creeping or standing has chords dominated by quantization noise: hold the last direction.
  # So does a chord pointing backwards (more than 90 degrees off), since the world's cars never
  # reverse. Unwrap while holding so the averages below never straddle the +-pi cut.
  out = np.zeros_like(angle)
  used = np.zeros_like(length)  # chord lengths, 0 where the direction was held
  prev = np.zeros(angle.shape[0])
  for j in range(angle.shape[1]):
    turn = np.arctan2(np.sin(angle[:, j] - prev), np.cos(angle[:, j] - prev))
    ok = (length[:, j] >= max(min_chord, 1e-9)) & (np.abs(turn) <= np.pi / 2)
    prev = np.where(ok, prev + turn, prev)
    out[:, j] = prev
    used[:, j] = np.where(ok, length[:, j], 0.0)
  # On a circular arc a chord points along the heading at its own midpoint, and heading is linear in
  # arc length; so the heading at pose j interpolates the two chord directions around it by length
  # (the last pose extrapolates the last two). Exact on arcs with equal spacing; with unequal spacing
  # (speeding up, slowing down) chord lengths stand in for arc lengths, off by ~1e-4 rad on turns.
  la, lb = used[:, :-1], used[:, 1:]
  tot = la + lb
  w = np.where(tot > 0, la / np.where(tot > 0, tot, 1.0), 0.5)
  heading = np.empty_like(out)
  heading[:, :-1] = out[:, :-1] + w * (out[:, 1:] - out[:, :-1])
  l7, l8 = used[:, -2], used[:, -1]
  w_end = np.where(l7 + l8 > 0, l8 / np.where(l7 + l8 > 0, l7 + l8, 1.0), 0.5)
  heading[:, -1] = out[:, -1] + w_end * (out[:, -1] - out[:, -2])
  return heading


def from_representation(rep: np.ndarray, representation: str, min_chord: float) -> np.ndarray:
  """The encoded channels [B, 8, D] -> trajectories [B, 8, 3] (float64)."""
  rep = np.asarray(rep, np.float64)
  if representation.startswith("delta"):
    rep = np.cumsum(rep, axis=1)
  if representation.endswith("_xy"):
    rep = np.concatenate([rep, heading_from_path(rep, min_chord)[..., None]], axis=-1)
  return rep


def fallback_trajectory() -> np.ndarray:
  """What an invalid token sequence decodes to: all zeros, i.e. stay at the current pose."""
  return np.zeros((HORIZON, POSE_DIM), np.float32)


def _check_trajectories(traj: Any) -> np.ndarray:
  traj = np.asarray(traj)
  if traj.ndim != 3 or traj.shape[1:] != (HORIZON, POSE_DIM):
    raise ValueError(f"trajectories: expected shape [B, {HORIZON}, {POSE_DIM}], got {traj.shape}")
  if not np.all(np.isfinite(traj)):
    raise ValueError("trajectories: expected finite values, got NaN or inf")
  return traj.astype(np.float64)


def _symbols(ints: np.ndarray) -> list[str]:
  """Integers [B, N] in [0, alphabet) -> one string of N private-use symbols per row."""
  return ["".join(map(chr, row)) for row in (ints + _SYMBOL_BASE).tolist()]


# ------------------------------------------------------------------------------------------------
# The tokenizer.
# ------------------------------------------------------------------------------------------------


class FastTokenizer:
  """A fitted FAST tokenizer: normalization statistics, integer offset and a BPE model.

  Build one with ``fit`` or ``load``. Ids are in [0, ``vocab_size``): ``config.vocab_size`` with BPE,
  which may stop merging before it fills the vocabulary (``num_tokens`` <= ``vocab_size``; ids at or
  above ``num_tokens`` then decode as invalid), and the alphabet without it (``config.bpe=False``).
  """

  def __init__(self, config: FastConfig, centre: np.ndarray, halfrange: np.ndarray, min_int: int,
               alphabet_size: int, bpe: Tokenizer):
    self.config = config
    self.centre = np.asarray(centre, np.float64)  # [D] normalized = (value - centre) / halfrange
    self.halfrange = np.asarray(halfrange, np.float64)  # [D] > 0
    self.min_int = int(min_int)  # rounded coefficient that maps to symbol 0
    self.alphabet_size = int(alphabet_size)  # symbols 0 .. alphabet_size - 1 are single tokens
    self.bpe = bpe
    if self.centre.shape != (config.dims,) or self.halfrange.shape != (config.dims,):
      raise ValueError(f"normalization stats: expected shape [{config.dims}], got {self.centre.shape} "
                       f"and {self.halfrange.shape}")
    if not np.all(self.halfrange > 0) or not np.all(np.isfinite(self.centre)):
      raise ValueError(f"normalization stats: expected finite centre and halfrange > 0, got "
                       f"{self.centre} and {self.halfrange}")
    self.num_tokens = bpe.get_vocab_size()
    if self.num_tokens > config.vocab_size:
      raise ValueError(f"BPE model has {self.num_tokens} tokens, more than vocab_size={config.vocab_size}")
    # Decode table: token id -> its symbols as integers (-1 padded). BPE decoding is concatenation of
    # token strings, so a lookup decodes a whole batch with numpy gathers.
    vocab = bpe.get_vocab()
    if sorted(vocab.values()) != list(range(self.num_tokens)):
      raise ValueError("BPE model: expected token ids 0 .. num_tokens - 1 without gaps")
    width = max(len(s) for s in vocab)
    self._token_len = np.zeros(self.num_tokens, np.int64)
    self._token_sym = np.full((self.num_tokens, width), -1, np.int64)
    for s, i in vocab.items():
      codes = np.array([ord(c) - _SYMBOL_BASE for c in s], np.int64)
      if np.any(codes < 0) or np.any(codes >= self.alphabet_size):
        raise ValueError(f"BPE token {i} holds symbols outside the alphabet of {self.alphabet_size}")
      self._token_len[i] = len(codes)
      self._token_sym[i, :len(codes)] = codes
    self._fingerprint: str | None = None

  @property
  def vocab_size(self) -> int:
    """Size of the id space a consumer reserves (a policy's action ids): ``config.vocab_size`` with BPE,
    the alphabet (every id a single symbol) without."""
    return self.config.vocab_size if self.config.bpe else self.num_tokens

  @property
  def token_lengths(self) -> np.ndarray:
    """Symbols held by each BPE id, int64 [num_tokens] (what constrained decoding counts)."""
    return self._token_len.copy()

  @property
  def token_symbols(self) -> np.ndarray:
    """Each BPE id's symbol integers, int64 [num_tokens, width], -1 padded (the decode table)."""
    return self._token_sym.copy()

  # -- numeric path -------------------------------------------------------------------------------

  def _coefficients(self, traj: np.ndarray) -> np.ndarray:
    """Trajectories [B, 8, 3] -> real-valued scaled DCT coefficients [B, 8 * D], FAST order."""
    rep = to_representation(traj, self.config.representation)
    norm = (rep - self.centre) / self.halfrange
    coeff = np.einsum("ft,btd->bfd", _DCT, norm) * self.config.scales
    # Row-major over [frequency, dimension]: all dimensions' lowest frequency first (FAST's order).
    return coeff.reshape(coeff.shape[0], -1)

  def quantize(self, trajectories: Any) -> tuple[np.ndarray, np.ndarray]:
    """Trajectories [B, 8, 3] -> symbol integers [B, 8 * D] in [0, alphabet_size), and clipped [B].

    ``clipped[b]`` is True when a coefficient of trajectory b fell outside the alphabet and was clamped
    to its edge (the round trip of that trajectory is then not exact to the rounding step).
    """
    coeff = self._coefficients(_check_trajectories(trajectories))
    ints = np.rint(coeff).astype(np.int64) - self.min_int  # np.rint rounds half to even
    clipped = np.any((ints < 0) | (ints >= self.alphabet_size), axis=1)
    return np.clip(ints, 0, self.alphabet_size - 1), clipped

  def dequantize(self, ints: np.ndarray) -> np.ndarray:
    """Symbol integers [B, 8 * D] -> trajectories [B, 8, 3] float32 (inverse of ``quantize``)."""
    ints = np.asarray(ints, np.int64)
    coeff = (ints + self.min_int).astype(np.float64).reshape(-1, HORIZON, self.config.dims)
    norm = np.einsum("ft,bfd->btd", _DCT, coeff / self.config.scales)
    rep = norm * self.halfrange + self.centre
    return from_representation(rep, self.config.representation, self.config.min_chord).astype(np.float32)

  # -- tokens -------------------------------------------------------------------------------------

  def encode(self, trajectory: Any) -> list[int]:
    """One trajectory [8, 3] -> BPE ids, each in [0, vocab_size); at most 8 * D of them."""
    traj = np.asarray(trajectory)
    if traj.shape != (HORIZON, POSE_DIM):
      raise ValueError(f"trajectory: expected shape [{HORIZON}, {POSE_DIM}], got {traj.shape}")
    ids, lengths = self.encode_batch(traj[None])
    return ids[0, :lengths[0]].tolist()

  def encode_batch(self, trajectories: Any, pad_id: int = -1) -> tuple[np.ndarray, np.ndarray]:
    """Trajectories [B, 8, 3] -> (ids int32 [B, 8 * D] padded with ``pad_id``, lengths int32 [B]).

    The width is fixed at 8 * D, the longest possible sequence (every token holds >= 1 symbol), so
    batches from different splits stack and jitted consumers see one shape.
    """
    ints, _ = self.quantize(trajectories)
    encodings = self.bpe.encode_batch(_symbols(ints), add_special_tokens=False)
    ids = np.full((len(encodings), self.config.num_symbols), pad_id, np.int32)
    lengths = np.zeros(len(encodings), np.int32)
    for b, enc in enumerate(encodings):
      ids[b, :len(enc.ids)] = enc.ids
      lengths[b] = len(enc.ids)
    return ids, lengths

  def decode(self, ids: Any) -> tuple[np.ndarray, bool]:
    """BPE ids -> (trajectory float32 [8, 3], valid). Never raises.

    Anything that is not a 1-D sequence of integers in [0, num_tokens) whose tokens hold exactly
    8 * D symbols gives ``(fallback_trajectory(), False)``.
    """
    arr = _as_int_array(ids, ndim=1)
    if arr is None or arr.size == 0:
      return fallback_trajectory(), False
    traj, valid = self.decode_batch(arr[None])
    return traj[0], bool(valid[0])

  def decode_batch(self, ids: Any, lengths: Any = None, relaxed: bool = False
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Ids [B, L] (first ``lengths[b]`` of row b; all L if None) -> (float32 [B, 8, 3], valid bool [B]).

    Vectorized over the batch; never raises on bad ids (invalid rows get the fallback trajectory). A
    malformed ``ids`` array (not 2-D, not integers) makes every row invalid. ``relaxed``: a row of in-range
    ids holding more or fewer than 8 * D symbols is truncated / zero-padded to 8 * D and decoded (openpi's
    and LeRobot's ``relaxed_decoding`` for pi0-FAST) instead of being invalid.
    """
    arr = _as_int_array(ids, ndim=2)
    if arr is None:
      b = _batch_size(ids)
      return np.zeros((b, HORIZON, POSE_DIM), np.float32), np.zeros(b, bool)
    b, width = arr.shape
    if lengths is None:
      lens = np.full(b, width, np.int64)
    else:
      lens = _as_int_array(lengths, ndim=1)
      if lens is None or lens.shape != (b,):
        return np.zeros((b, HORIZON, POSE_DIM), np.float32), np.zeros(b, bool)
      lens = np.clip(lens, 0, width)
    n_sym = self.config.num_symbols
    used = np.arange(width)[None, :] < lens[:, None]
    in_range = (arr >= 0) & (arr < self.num_tokens)
    safe = np.where(used & in_range, arr, 0)
    tok_len = np.where(used & in_range, self._token_len[safe], 0)  # [B, L]
    valid = (lens > 0) & ~np.any(used & ~in_range, axis=1)
    if not relaxed:
      valid &= tok_len.sum(axis=1) == n_sym
    out = np.zeros((b, HORIZON, POSE_DIM), np.float32)
    if np.any(valid):
      sym = self._token_sym[safe[valid]]  # [b_valid, L, width]
      keep = np.arange(sym.shape[-1])[None, None, :] < tok_len[valid][..., None]
      # Each row's symbols in sequence order, cut or zero-padded (coefficient 0) to T * D.
      rows = [row[k][:n_sym] for row, k in zip(sym, keep)]
      ints = np.stack([np.concatenate([r, np.full(n_sym - len(r), -self.min_int, r.dtype)]) for r in rows])
      out[valid] = self.dequantize(ints)
    finite = np.all(np.isfinite(out), axis=(1, 2))
    out[~finite] = 0.0
    return out, valid & finite

  # -- identity, persistence ----------------------------------------------------------------------

  def _meta(self) -> dict[str, Any]:
    config = self.config.to_dict()
    # Fields added after format 1 are left out at their defaults, so older fingerprints still hold.
    if config["bpe"]:
      del config["bpe"]
    if not config["dim_scale"]:
      del config["dim_scale"]
    return {
        "format_version": _FORMAT_VERSION,
        "config": config,
        # float64 repr round-trips exactly through JSON.
        "centre": [float(v) for v in self.centre],
        "halfrange": [float(v) for v in self.halfrange],
        "min_int": self.min_int,
        "alphabet_size": self.alphabet_size,
        "num_tokens": self.num_tokens,
        "symbol_base": _SYMBOL_BASE,
        "horizon": HORIZON,
    }

  @property
  def fingerprint(self) -> str:
    """sha256 of everything that determines the ids: statistics, config and the BPE model."""
    if self._fingerprint is None:
      h = hashlib.sha256(json.dumps(self._meta(), sort_keys=True).encode())
      h.update(self.bpe.to_str().encode())
      self._fingerprint = h.hexdigest()
    return self._fingerprint

  def save(self, directory: str | os.PathLike) -> None:
    """Writes ``fast_bpe.json`` (the tokenizers model) and ``fast_tokenizer.json`` (stats, config)."""
    os.makedirs(directory, exist_ok=True)
    files.atomic_write_text(os.path.join(directory, BPE_FILE), self.bpe.to_str(pretty=True))
    meta = dict(self._meta(), fingerprint=self.fingerprint)
    files.atomic_write_text(os.path.join(directory, META_FILE), json.dumps(meta, indent=2, sort_keys=True))


def load(directory: str | os.PathLike) -> FastTokenizer:
  """The tokenizer that ``FastTokenizer.save(directory)`` wrote; checks it is complete and unaltered."""
  meta_path = os.path.join(directory, META_FILE)
  bpe_path = os.path.join(directory, BPE_FILE)
  try:
    with open(meta_path, encoding="utf-8") as f:
      meta = json.load(f)
    bpe = Tokenizer.from_file(bpe_path)
  except Exception as e:  # OSError, JSONDecodeError, and the bare Exception tokenizers raises
    raise ValueError(f"cannot load a FAST tokenizer from {os.fspath(directory)!r} ({meta_path}, {bpe_path}): "
                     f"{e}") from e
  if not isinstance(meta, dict) or meta.get("format_version") != _FORMAT_VERSION \
      or meta.get("symbol_base") != _SYMBOL_BASE:
    raise ValueError(f"{meta_path}: not a FAST tokenizer of format version {_FORMAT_VERSION}")
  try:
    tok = FastTokenizer(FastConfig(**meta["config"]), np.array(meta["centre"]), np.array(meta["halfrange"]),
                        meta["min_int"], meta["alphabet_size"], bpe)
  except (KeyError, TypeError, ValueError) as e:
    raise ValueError(f"{meta_path}: malformed FAST tokenizer ({type(e).__name__}: {e})") from e
  if meta.get("fingerprint") != tok.fingerprint:
    raise ValueError(f"{meta_path}: fingerprint mismatch; {bpe_path} and {meta_path} do not belong together")
  return tok


def fit(trajectories: Any, config: FastConfig) -> FastTokenizer:
  """Fits normalization, the integer range and the BPE model on training trajectories.

  Deterministic: the same trajectories and config give the same tokenizer (the same fingerprint).

  Args:
    trajectories: float [N, 8, 3] training trajectories (ego frame at t).
    config: the tokenizer's knobs.

  Returns:
    The fitted ``FastTokenizer``.

  Raises:
    ValueError: on malformed trajectories, or when the alphabet the data needs does not fit the
      vocabulary (raise ``vocab_size`` or lower ``scale``).
  """
  traj = _check_trajectories(trajectories)
  if traj.shape[0] < 2:
    raise ValueError(f"trajectories: need at least 2 to fit quantiles, got {traj.shape[0]}")
  rep = to_representation(traj, config.representation).reshape(-1, config.dims)
  q_low = np.quantile(rep, config.quantile_low, axis=0)
  q_high = np.quantile(rep, config.quantile_high, axis=0)
  halfrange = np.maximum((q_high - q_low) / 2.0, config.min_halfrange)
  centre = (q_high + q_low) / 2.0
  # Standing still (all channels 0) must round-trip exactly, or a car waiting at a red light decodes
  # as creeping forward. A constant signal only has a DC coefficient, sqrt(T) * scale * z0 for the
  # normalized zero z0, so nudge the centre (by at most half a rounding step) until that is an integer.
  step = 1.0 / (math.sqrt(HORIZON) * config.scales)
  z0 = np.round(-centre / halfrange / step) * step
  centre = -z0 * halfrange
  # Provisional tokenizer for the numeric path only (an empty BPE); the integer range comes from it.
  probe = FastTokenizer(config, centre, halfrange, 0, 1, _alphabet_bpe(1))
  rounded = np.rint(probe._coefficients(traj)).astype(np.int64)
  lo, hi = int(rounded.min()), int(rounded.max())
  margin = int(math.ceil(config.alphabet_margin * (hi - lo)))
  min_int = lo - margin
  alphabet_size = hi + margin - min_int + 1
  if alphabet_size > config.vocab_size:
    raise ValueError(f"FastConfig.vocab_size: expected >= the alphabet of {alphabet_size} symbols that "
                     f"scale={config.scale} needs on this data, got {config.vocab_size}")
  if not config.bpe:  # FAST without BPE: the alphabet alone, one token per symbol
    return FastTokenizer(config, centre, halfrange, min_int, alphabet_size, _alphabet_bpe(alphabet_size))
  bpe = Tokenizer(models.BPE())  # no normalizer, no pre-tokenizer, no unk: symbols are the alphabet
  trainer = trainers.BpeTrainer(
      vocab_size=config.vocab_size,
      min_frequency=config.min_frequency,
      show_progress=False,
      special_tokens=[],
      initial_alphabet=[chr(_SYMBOL_BASE + i) for i in range(alphabet_size)],
      limit_alphabet=alphabet_size,
  )
  bpe.train_from_iterator(_symbols(rounded - min_int), trainer=trainer, length=traj.shape[0])
  return FastTokenizer(config, centre, halfrange, min_int, alphabet_size, bpe)


def _alphabet_bpe(size: int) -> Tokenizer:
  vocab = {chr(_SYMBOL_BASE + i): i for i in range(size)}
  return Tokenizer(models.BPE(vocab=vocab, merges=[]))


def _as_int_array(x: Any, ndim: int) -> np.ndarray | None:
  """x as an int64 array of ``ndim`` dims, or None if it is not one (never raises)."""
  try:
    arr = np.asarray(x)
    if arr.ndim != ndim:
      return None
    if arr.size == 0:
      return arr.astype(np.int64)
    if arr.dtype.kind in "iub":
      return arr.astype(np.int64)
    if arr.dtype.kind == "f" and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr)) \
        and np.all(np.abs(arr) < 2**62):
      return arr.astype(np.int64)
    if arr.dtype == object:
      return _as_int_array(np.array(arr.tolist(), dtype=np.int64), ndim)
  except (TypeError, ValueError, OverflowError):
    pass
  return None


def _batch_size(x: Any) -> int:
  try:
    return len(x)
  except TypeError:
    return 0


def naive_binning_error(train: Any, test: Any, bins: int = 256) -> tuple[float, float]:
  """Round-trip (ADE, max error) in m of naive per-dimension binning: 24 tokens per trajectory.

  The RT-2 / OpenVLA baseline FAST compares against: every (pose, dimension) value becomes one of
  ``bins`` uniform bins between the training 1st and 99th percentile of that dimension (clipped).
  """
  train, test = _check_trajectories(train), _check_trajectories(test)
  lo = np.quantile(train.reshape(-1, POSE_DIM), 0.01, axis=0)
  hi = np.quantile(train.reshape(-1, POSE_DIM), 0.99, axis=0)
  width = np.maximum(hi - lo, 1e-6) / bins
  idx = np.clip(np.floor((test - lo) / width), 0, bins - 1)
  rec = lo + (idx + 0.5) * width
  err = np.linalg.norm(rec[..., :2] - test[..., :2], axis=-1)
  return float(err.mean()), float(err.max())


def round_trip_errors(tokenizer: FastTokenizer, trajectories: Any) -> dict[str, Any]:
  """Encodes and decodes ``trajectories`` [B, 8, 3]; token counts and errors of the round trip.

  Returns:
    A dict: tokens_mean, tokens_max, ade_m (mean over poses and trajectories of the xy error), max_error_m,
    fde_m (mean final-pose error), heading_mae_rad, heading_max_rad, clipped_share, invalid_share.
  """
  traj = _check_trajectories(trajectories)
  ids, lengths = tokenizer.encode_batch(traj)
  rec, valid = tokenizer.decode_batch(ids, lengths)
  err = np.linalg.norm(rec[..., :2].astype(np.float64) - traj[..., :2], axis=-1)  # [B, 8]
  dh = np.abs(np.arctan2(np.sin(rec[..., 2] - traj[..., 2]), np.cos(rec[..., 2] - traj[..., 2])))
  _, clipped = tokenizer.quantize(traj)
  return {
      "tokens_mean": float(lengths.mean()),
      "tokens_max": int(lengths.max()),
      "ade_m": float(err.mean()),
      "max_error_m": float(err.max()),
      "fde_m": float(err[:, -1].mean()),
      "heading_mae_rad": float(dh.mean()),
      "heading_max_rad": float(dh.max()),
      "clipped_share": float(clipped.mean()),
      "invalid_share": float(1.0 - valid.mean()),
  }
