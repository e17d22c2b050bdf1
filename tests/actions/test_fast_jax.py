"""Tests of the pure-JAX FAST decoder (dynvla_jax.actions.fast_jax) against the numpy spec.

The numpy ``fast.FastTokenizer.decode_batch`` is the reference: every test decodes the same ids with both
and requires equal validity flags, trajectories within 1e-4 m / rad (float32 vs float64), and exact zeros
for invalid rows. Tokenizers are fitted on synthetic kinematic trajectories (``actions.synthetic``).
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from dynvla_jax.actions import fast, fast_jax, synthetic

ATOL = 1e-4


@pytest.fixture(scope="module")
def data():
  return synthetic.trajectories(512, seed=0), synthetic.trajectories(64, seed=1)


@pytest.fixture(scope="module")
def tok(data):
  return fast.fit(data[0], fast.get_config("tiny"))  # representation "delta"


@pytest.fixture(scope="module")
def tok_abs(data):
  return fast.fit(data[0], fast.get_config("tiny", representation="absolute"))


@pytest.fixture(scope="module")
def decode_jit():
  return jax.jit(fast_jax.decode)


def _assert_matches_numpy(tokenizer, decode_jit, ids, lengths):
  """JAX decode == numpy decode_batch on (ids, lengths); returns the numpy (traj, valid)."""
  ref, ref_valid = tokenizer.decode_batch(ids, lengths)
  got, got_valid = decode_jit(fast_jax.tables(tokenizer), ids, lengths)
  got, got_valid = np.asarray(got), np.asarray(got_valid)
  assert got.shape == ref.shape and got.dtype == np.float32 and got_valid.dtype == np.bool_
  np.testing.assert_array_equal(got_valid, ref_valid)
  np.testing.assert_allclose(got, ref, atol=ATOL, rtol=0)
  assert np.all(got[~got_valid] == 0.0)
  return ref, ref_valid


def _single_symbol_ids(tokenizer, ids, lengths):
  """The same trajectories tokenized one symbol per token (a valid, non-canonical BPE sequence)."""
  vocab = tokenizer.bpe.get_vocab()
  out = np.full((ids.shape[0], tokenizer.config.num_symbols), -1, np.int32)
  for b in range(ids.shape[0]):
    symbols = "".join(tokenizer.bpe.id_to_token(int(i)) for i in ids[b, :lengths[b]])
    out[b] = [vocab[c] for c in symbols]
  return out, np.full(ids.shape[0], tokenizer.config.num_symbols, np.int32)


def test_tables_pytree_and_statics(tok):
  t = fast_jax.tables(tok)
  leaves = jax.tree_util.tree_leaves(t)
  assert len(leaves) == 5  # token_len, token_sym, centre, halfrange, scales; the rest is static
  assert t.token_len.dtype == np.int32 and t.token_sym.dtype == np.int32
  assert t.token_len.shape == (tok.num_tokens,) and t.num_tokens == tok.num_tokens
  np.testing.assert_array_equal(t.scales, np.full(3, tok.config.scale, np.float32))
  assert (t.min_int, t.dims, t.num_symbols, t.representation) == (tok.min_int, 3, 24, "delta")


def test_real_encodings_match_numpy(tok, data, decode_jit):
  ids, lengths = tok.encode_batch(data[1])
  assert ids.shape == (64, 24) and lengths.max() < 24  # padding (-1) present in every row
  ref, valid = _assert_matches_numpy(tok, decode_jit, ids, lengths)
  assert valid.all()
  assert np.abs(ref[..., :2] - data[1][..., :2]).max() < 2.0  # a real round trip, not two zero arrays


def test_non_canonical_tokenization_is_valid_in_both(tok, data, decode_jit):
  ids, lengths = tok.encode_batch(data[1][:16])
  single, single_len = _single_symbol_ids(tok, ids, lengths)
  ref, valid = _assert_matches_numpy(tok, decode_jit, single, single_len)
  assert valid.all()
  np.testing.assert_array_equal(ref, tok.decode_batch(ids, lengths)[0])


def test_corrupted_inputs_match_numpy(tok, data, decode_jit):
  ids, lengths = tok.encode_batch(data[1][:16])
  width = ids.shape[1] + 4  # room for an extra token after the longest row
  base = np.full((16, width), -1, np.int32)
  base[:, :ids.shape[1]] = ids
  n = tok.num_tokens
  huge = np.iinfo(np.int32).max
  rows, lens, expect = [], [], []

  def add(row, length, valid):
    rows.append(row)
    lens.append(length)
    expect.append(valid)

  for b in range(16):
    row, ln = base[b].copy(), int(lengths[b])
    k = b % 8
    if k == 0:  # untouched
      add(row, ln, True)
    elif k == 1:  # truncated by one token
      add(row, ln - 1, False)
    elif k == 2:  # an extra token appended
      row[ln] = row[0]
      add(row, ln + 1, False)
    elif k == 3:  # an out-of-range id inside the used part
      row[b % ln] = [-5, n, huge][b % 3]
      add(row, ln, False)
    elif k == 4:  # out-of-range ids beyond the used part are ignored
      row[ln:ln + 4] = [-5, n, huge, 2**30]
      add(row, ln, True)
    elif k == 5:  # nothing used
      add(row, [0, -3][b % 2], False)
    elif k == 6:  # lengths > L: clipped to L, so the -1 padding is read
      add(row, width + 7, False)
    else:  # a one-symbol token swapped for another one: still valid, different trajectory
      same = np.flatnonzero(tok._token_len == tok._token_len[row[0]])
      row[0] = same[same != row[0]][0]
      add(row, ln, True)
  bad, bad_len = np.stack(rows), np.array(lens, np.int32)
  _, valid = _assert_matches_numpy(tok, decode_jit, bad, bad_len)
  np.testing.assert_array_equal(valid, expect)


def test_lengths_beyond_width_on_a_full_row(tok, data, decode_jit):
  ids, lengths = tok.encode_batch(data[1][:16])
  single, single_len = _single_symbol_ids(tok, ids, lengths)  # every row fills all 24 ids
  _, valid = _assert_matches_numpy(tok, decode_jit, single, single_len + 5)
  assert valid.all()
  # L = 1: valid only where one BPE token holds the whole trajectory (standing still does).
  _, valid = _assert_matches_numpy(tok, decode_jit, ids[:, :1], np.full(16, 3, np.int32))
  np.testing.assert_array_equal(valid, lengths == 1)
  assert valid.any() and not valid.all()


def test_random_ids_match_numpy(tok, decode_jit):
  rng = np.random.default_rng(0)
  ids = rng.integers(-3, tok.num_tokens + 3, size=(256, 30)).astype(np.int32)
  lengths = rng.integers(-2, 33, size=256).astype(np.int32)
  # Some rows that are valid by construction: random symbol strings, one symbol per token.
  vocab = tok.bpe.get_vocab()
  sym = rng.integers(0, tok.alphabet_size, size=(32, 24))
  ids[:32, :24] = [[vocab[chr(fast._SYMBOL_BASE + s)] for s in row] for row in sym]
  lengths[:32] = 24
  _, valid = _assert_matches_numpy(tok, decode_jit, ids, lengths)
  assert valid[:32].all() and not valid[32:].all()


def test_jit_and_vmap_agree_with_unbatched(tok, data):
  ids, lengths = tok.encode_batch(data[1][:48])
  lengths = lengths.copy()
  lengths[::5] -= 1  # some invalid rows too
  # jit / vmap may fuse or reorder float32 ops: a few ulps (~4e-6 m at 60 m), not bit equality.
  t = fast_jax.tables(tok)
  eager, eager_valid = fast_jax.decode(t, ids, lengths)
  jitted, jitted_valid = jax.jit(fast_jax.decode)(t, ids, lengths)
  np.testing.assert_array_equal(jitted_valid, eager_valid)
  np.testing.assert_allclose(jitted, eager, atol=1e-5, rtol=0)
  groups = jax.jit(jax.vmap(fast_jax.decode, in_axes=(None, 0, 0)))
  g_traj, g_valid = groups(t, ids.reshape(6, 8, -1), lengths.reshape(6, 8))
  assert g_traj.shape == (6, 8, 8, 3) and g_valid.shape == (6, 8)
  np.testing.assert_array_equal(np.asarray(g_valid).reshape(48), eager_valid)
  np.testing.assert_allclose(np.asarray(g_traj).reshape(48, 8, 3), eager, atol=1e-5, rtol=0)
  # vmap over single rows (decode's batch axis of 1), as a per-sample consumer would.
  rows = jax.vmap(lambda i, n: fast_jax.decode(t, i[None], n[None]))(ids, lengths)
  np.testing.assert_array_equal(np.asarray(rows[1])[:, 0], eager_valid)
  np.testing.assert_allclose(np.asarray(rows[0])[:, 0], eager, atol=1e-5, rtol=0)


def test_absolute_representation_matches_numpy(tok_abs, data, decode_jit):
  ids, lengths = tok_abs.encode_batch(data[1])
  _, valid = _assert_matches_numpy(tok_abs, decode_jit, ids, lengths)
  assert valid.all()
  bad_len = lengths.copy()
  bad_len[::3] += 1  # reads the -1 padding; a full row (24 ids) is clipped back to 24 and stays valid
  bad_len[1::3] = 0
  _, valid = _assert_matches_numpy(tok_abs, decode_jit, ids, bad_len)
  np.testing.assert_array_equal(valid[::3], lengths[::3] == 24)
  assert not valid[1::3].any() and valid[2::3].all()


@pytest.mark.parametrize("rep", ["delta_xy", "absolute_xy"])
def test_xy_representations_rejected(data, rep):
  tk = fast.fit(data[0][:128], fast.get_config("tiny", representation=rep))
  with pytest.raises(ValueError, match=f"'{rep}'.*heading"):
    fast_jax.tables(tk)


def test_host_int64_ids_saturate_instead_of_wrapping(tok, data):
  ids, lengths = tok.encode_batch(data[1][:8])
  ids64, len64 = ids.astype(np.int64), lengths.astype(np.int64)
  ids64[::2, 0] += 2**32  # wraps back to a valid id in a plain int32 cast
  len64[1::4] += 2**32  # wraps to the same length in a plain int32 cast; numpy clips it to L
  ref, ref_valid = tok.decode_batch(ids64, len64)
  got, got_valid = fast_jax.decode(fast_jax.tables(tok), ids64, len64)
  np.testing.assert_array_equal(got_valid, ref_valid)
  np.testing.assert_allclose(got, ref, atol=ATOL, rtol=0)
  assert not ref_valid[::2].any()


def test_decode_rejects_bad_shapes_and_dtypes(tok):
  t = fast_jax.tables(tok)
  with pytest.raises(ValueError, match="expected ids"):
    fast_jax.decode(t, np.zeros((4,), np.int32), np.zeros(4, np.int32))
  with pytest.raises(ValueError, match="expected ids"):
    fast_jax.decode(t, np.zeros((4, 24), np.int32), np.zeros(3, np.int32))
  with pytest.raises(ValueError, match="expected integer ids"):
    fast_jax.decode(t, np.zeros((4, 24), np.float32), np.zeros(4, np.int32))


def test_relaxed_decoding_cuts_and_zero_pads_the_symbol_count(tok, data):
  """openpi's relaxed FAST decoding: a short row decodes with its missing (highest-frequency)
  coefficients at zero, a long row is cut to 8 * D symbols; JAX == numpy; strict rejects both."""
  ids, lengths = tok.encode_batch(data[1][:16])
  one, n_one = _single_symbol_ids(tok, ids, lengths)  # one symbol per id: cut / pad one symbol at a time
  n_sym = tok.config.num_symbols
  t = fast_jax.tables(tok)
  short = n_one - 3  # the last three coefficients (highest frequency) are missing
  long = np.concatenate([one, one[:, :5]], axis=1)  # five extra symbols after the full plan
  n_long = np.full(len(one), n_sym + 5, np.int32)
  for ids_, lens_ in ((one, short), (long, n_long)):
    np.testing.assert_array_equal(np.asarray(fast_jax.symbol_counts(t, ids_, lens_)), lens_)
    strict, strict_valid = tok.decode_batch(ids_, lens_)
    assert not strict_valid.any() and np.all(strict == 0.0)
    ref, ref_valid = tok.decode_batch(ids_, lens_, relaxed=True)
    got, got_valid = jax.jit(fast_jax.decode, static_argnums=3)(t, ids_, lens_, True)
    assert ref_valid.all()
    np.testing.assert_array_equal(np.asarray(got_valid), ref_valid)
    np.testing.assert_allclose(np.asarray(got), ref, atol=ATOL, rtol=0)
  # The long rows are the exact plans (the extra symbols are dropped).
  exact, _ = tok.decode_batch(one, n_one)
  np.testing.assert_allclose(tok.decode_batch(long, n_long, relaxed=True)[0], exact, atol=1e-6)
  # The short rows are the exact plans with the last three coefficients set to 0.
  ints, _ = tok.quantize(data[1][:16])  # the symbols the ids spell
  ints[:, -3:] = -tok.min_int  # the symbol of coefficient 0
  np.testing.assert_allclose(tok.decode_batch(one, short, relaxed=True)[0], tok.dequantize(ints), atol=1e-6)
  # Rows with an out-of-range id stay invalid when relaxed.
  bad = one.copy()
  bad[:, 0] = tok.num_tokens
  _, v = tok.decode_batch(bad, n_one, relaxed=True)
  assert not v.any()
  assert not np.asarray(fast_jax.decode(t, bad, n_one, True)[1]).any()


def test_dim_scale_matches_numpy(data, decode_jit):
  """Per-dimension scales (FastConfig.dim_scale) reach the JAX decoder: it equals numpy's decode."""
  fine = fast.fit(data[0], fast.get_config("tiny", bpe=False, dim_scale=(1.0, 2.0, 4.0)))
  np.testing.assert_allclose(fast_jax.tables(fine).scales, fine.config.scales.astype(np.float32))
  ids, lengths = fine.encode_batch(data[1])
  _, valid = _assert_matches_numpy(fine, decode_jit, ids, lengths)
  assert valid.all()
