"""Pure-JAX, jit-able decoder of FAST action ids (the inverse half of ``dynvla_jax.actions.fast``).

The transformer policy writes its plan as FAST ids; GRPO rewards (PDM scores) and the evaluation
metrics are computed inside compiled JAX steps, so the ids must turn into trajectories there too,
without a host round trip through the numpy / HuggingFace ``tokenizers`` implementation. This module
does that with gathers over the fitted tokenizer's decode tables.

The specification is ``fast.FastTokenizer.decode_batch``: for the same ids and lengths, ``decode`` gives
the same validity flags and the same trajectories up to float32 rounding (numpy computes in float64;
the two agree to ~1e-5 m on the world's trajectories). In short: only the first ``lengths[b]`` ids of
row b count (lengths clipped to [0, L]); a row is valid iff it uses at least one id, every used id is
in [0, num_tokens), the used tokens hold exactly 8 * D symbols in total (any tokenization, canonical
BPE or not), and the result is finite; an invalid row decodes to the all-zero fallback trajectory
(``fast.fallback_trajectory``: stand still at the current pose).

``relaxed=True`` is the decoding openpi and LeRobot use for pi0-FAST (their ``relaxed_decoding``): a
row whose tokens hold more or fewer than 8 * D symbols is truncated, or padded with zero coefficients,
to 8 * D instead of being invalid. FAST orders the coefficients low frequency first, so a short row
only misses its highest-frequency terms. ``symbol_counts`` says which rows were exact.

Only the representations whose heading is encoded (``delta``, the default, and ``absolute``) are
supported: the ``_xy`` ones rebuild heading from the path with a sequential hold-the-last-direction
scan (``fast.heading_from_path``) that is not ported; ``tables`` rejects them.

Usage::

  t = fast_jax.tables(tokenizer)  # once, on the host
  traj, valid = jax.jit(fast_jax.decode)(t, ids, lengths)  # ids int32 [B, L], lengths int32 [B]
"""

from __future__ import annotations

from flax import struct
import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax.actions import fast

SUPPORTED_REPRESENTATIONS: tuple[str, ...] = ("absolute", "delta")


@struct.dataclass
class FastDecodeTables:
  """The fitted ``FastTokenizer``'s decode tables and statistics as a pytree (arrays are leaves).

  Build it with ``tables``; pass it to ``decode`` as an ordinary (jit / vmap) argument.
  """

  token_len: jax.Array  # int32 [num_tokens]: symbols held by each BPE token (>= 1)
  token_sym: jax.Array  # int32 [num_tokens, width]: each token's symbol integers, -1 padded
  centre: jax.Array  # float32 [D]: normalization centre (value = normalized * halfrange + centre)
  halfrange: jax.Array  # float32 [D]: normalization half range (> 0)
  scales: jax.Array  # float32 [D]: each dimension's DCT coefficients were multiplied by this
  min_int: int = struct.field(pytree_node=False)  # rounded coefficient that symbol 0 stands for
  dims: int = struct.field(pytree_node=False)  # D: channels per pose
  num_symbols: int = struct.field(pytree_node=False)  # 8 * D: symbols (integers) per trajectory
  representation: str = struct.field(pytree_node=False)  # one of SUPPORTED_REPRESENTATIONS

  @property
  def num_tokens(self) -> int:
    """Tokens of the BPE model; ids in [num_tokens, vocab_size) decode as invalid."""
    return self.token_len.shape[0]


def tables(tokenizer: fast.FastTokenizer) -> FastDecodeTables:
  """The decode tables of a fitted tokenizer, as device arrays.

  Args:
    tokenizer: a fitted ``fast.FastTokenizer`` (``fast.fit`` or ``fast.load``).

  Returns:
    The ``FastDecodeTables`` that ``decode`` needs.

  Raises:
    ValueError: if the tokenizer's representation is not one of ``SUPPORTED_REPRESENTATIONS``.
  """
  rep = tokenizer.config.representation
  if rep not in SUPPORTED_REPRESENTATIONS:
    why = (" (the _xy representations rebuild heading from the path, fast.heading_from_path, which is "
           "not implemented in JAX)") if rep.endswith("_xy") else ""
    raise ValueError(f"fast_jax.tables: representation {rep!r} is not supported in JAX; expected one of "
                     f"{SUPPORTED_REPRESENTATIONS}{why}")
  sym = tokenizer.token_symbols
  if sym.size and int(sym.max()) >= 2**31 - 1:  # cannot happen (alphabet <= 6400); keeps int32 honest
    raise ValueError("fast_jax.tables: symbol integers do not fit int32")
  return FastDecodeTables(
      token_len=jnp.asarray(tokenizer.token_lengths.astype(np.int32)),
      token_sym=jnp.asarray(sym.astype(np.int32)),
      centre=jnp.asarray(np.asarray(tokenizer.centre, np.float32)),
      halfrange=jnp.asarray(np.asarray(tokenizer.halfrange, np.float32)),
      scales=jnp.asarray(np.asarray(tokenizer.config.scales, np.float32)),
      min_int=int(tokenizer.min_int),
      dims=int(tokenizer.config.dims),
      num_symbols=int(tokenizer.config.num_symbols),
      representation=rep,
  )


def decode(t: FastDecodeTables, ids: jax.Array, lengths: jax.Array, relaxed: bool = False
           ) -> tuple[jax.Array, jax.Array]:
  """FAST ids -> trajectories, as ``fast.FastTokenizer.decode_batch(ids, lengths, relaxed)``; jit / vmap safe.

  Args:
    t: the tokenizer's tables (``tables``).
    ids: integer [B, L] (L >= 1) BPE ids; only the first ``lengths[b]`` of row b are read, the rest may
      hold anything (padding). Computed in int32: host (numpy) int64 values beyond the int32 range
      saturate (so they stay out of range, as in numpy), traced int64 ones (jax x64 mode) must fit.
    lengths: integer [B] ids used per row; clipped to [0, L].
    relaxed: (static) truncate / zero-pad a row's symbols to ``num_symbols`` instead of rejecting it.

  Returns:
    (trajectory float32 [B, 8, 3] poses (x, y, heading) in the ego frame, valid bool [B]). An invalid
    row (no ids, an id outside [0, num_tokens), not exactly ``num_symbols`` symbols unless ``relaxed``,
    a non-finite result) is all zeros.

  Raises:
    ValueError: on a malformed shape or a non-integer dtype (static properties; numpy's decode_batch
      instead returns all-invalid rows, and accepts integral floats).
  """
  ids, lengths = _as_int32(ids, "ids"), _as_int32(lengths, "lengths")
  if ids.ndim != 2 or ids.shape[1] < 1 or lengths.shape != ids.shape[:1]:
    raise ValueError(f"fast_jax.decode: expected ids [B, L >= 1] and lengths [B], got {ids.shape} and "
                     f"{lengths.shape}")
  width = ids.shape[1]
  n_sym = t.num_symbols
  lens, used, in_range, safe, tok_len = _used_tokens(t, ids, lengths)
  total = tok_len.sum(axis=1)
  valid = (lens > 0) & ~jnp.any(used & ~in_range, axis=1)
  if not relaxed:
    valid = valid & (total == n_sym)
  # Symbol p of the concatenation lies in the token whose [start, end) holds p. For a valid row every
  # counted token holds >= 1 symbol, so "number of tokens ending at or before p" is that token's index
  # for every p < total; positions p >= total (only in a short relaxed row) are zero-padded below.
  end = jnp.cumsum(tok_len, axis=1)  # [B, L] inclusive
  start = end - tok_len
  pos = jnp.arange(n_sym)
  tok_idx = jnp.sum(end[:, None, :] <= pos[None, :, None], axis=-1)  # [B, n_sym]
  tok_idx = jnp.minimum(tok_idx, width - 1)  # only reached by invalid rows
  tok_id = jnp.take_along_axis(safe, tok_idx, axis=1)
  within = jnp.clip(pos[None, :] - jnp.take_along_axis(start, tok_idx, axis=1), 0, t.token_sym.shape[1] - 1)
  ints = t.token_sym[tok_id, within]  # [B, n_sym]; garbage (maybe -1) only in invalid rows / the padding
  coeff = jnp.where(pos[None, :] < total[:, None], ints.astype(jnp.float32), -t.min_int)  # relaxed: 0
  rep = dequantize(t, coeff)
  finite = jnp.all(jnp.isfinite(rep), axis=(1, 2))
  valid = valid & finite
  traj = jnp.where(valid[:, None, None], rep, 0.0).astype(jnp.float32)
  return traj, valid


def dequantize(t: FastDecodeTables, symbols: jax.Array) -> jax.Array:
  """Symbol values [B, 8 * D] (float; the symbol integers of decoded ids) -> poses [B, 8, 3].

  ``fast.FastTokenizer.dequantize`` in float32: coefficient = symbol + min_int, divided by the scale,
  inverse DCT, de-normalised (and summed over steps for the delta representation). A non-integer symbol
  is a coefficient between two rounding steps (``DecodeConfig.expected_channels``).
  """
  coeff = (symbols.astype(jnp.float32) + t.min_int).reshape(-1, fast.HORIZON, t.dims)
  dct = jnp.asarray(fast.dct_matrix(fast.HORIZON), jnp.float32)
  # HIGHEST: the default float32 matmul precision on GPU / TPU (TF32 / bf16 passes, ~3 significant
  # digits) would put cm-level errors on 60 m plans.
  norm = jnp.einsum("ft,bfd->btd", dct, coeff / t.scales, precision=jax.lax.Precision.HIGHEST)
  rep = norm * t.halfrange + t.centre
  if t.representation == "delta":
    rep = jnp.cumsum(rep, axis=1)
  return rep


def symbol_counts(t: FastDecodeTables, ids: jax.Array, lengths: jax.Array) -> jax.Array:
  """Symbols held by the first ``lengths[b]`` ids of each row (out-of-range ids count 0) -> int32 [B];
  a strictly decodable row holds exactly ``t.num_symbols``."""
  tok_len = _used_tokens(t, _as_int32(ids, "ids"), _as_int32(lengths, "lengths"))[-1]
  return tok_len.sum(axis=1).astype(jnp.int32)


def _used_tokens(t: FastDecodeTables, ids: jax.Array, lengths: jax.Array):
  """int32 ids [B, L], lengths [B] -> (lengths clipped to [0, L], used [B, L], in range [B, L], ids with the
  unused / out-of-range ones set to 0, symbols held per id [B, L] (0 where unused or out of range))."""
  lens = jnp.clip(lengths, 0, ids.shape[1])
  used = jnp.arange(ids.shape[1])[None, :] < lens[:, None]
  in_range = (ids >= 0) & (ids < t.num_tokens)
  ok = used & in_range
  safe = jnp.where(ok, ids, 0)
  return lens, used, in_range, safe, jnp.where(ok, t.token_len[safe], 0)


def _as_int32(x: jax.Array, name: str) -> jax.Array:
  """x as int32. JAX's default (x64 off) conversion wraps host int64 values modulo 2**32, which could turn
  a huge out-of-range id into a valid one; host values saturate at the int32 bounds instead."""
  if isinstance(x, (np.ndarray, np.generic, int, list, tuple)):
    arr = np.asarray(x)
    if arr.dtype.kind in "iu" and arr.size:
      info = np.iinfo(np.int32)
      arr = np.clip(arr, info.min, info.max) if arr.dtype.kind == "i" else np.minimum(arr, info.max)
    x = arr.astype(np.int32) if arr.dtype.kind in "iub" else arr
  x = jnp.asarray(x)
  if not (jnp.issubdtype(x.dtype, jnp.integer) or x.dtype == jnp.bool_):
    raise ValueError(f"fast_jax.decode: expected integer {name}, got dtype {x.dtype}")
  return x.astype(jnp.int32)
