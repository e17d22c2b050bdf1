"""Tests of the FAST action tokenizer (dynvla_jax.actions.fast; Pertsch et al. 2025, DynVLA App. B).

All on synthetic kinematic trajectories (``dynvla_jax.actions.synthetic``); the world dataset's round
trip is in ``test_fast_world.py``. Fits take tens of milliseconds, so most tests fit their own.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

from hypothesis import HealthCheck, given, settings, strategies as st
import numpy as np
import pytest
import scipy.fft

from dynvla_jax.actions import fast, synthetic

T, P = fast.HORIZON, fast.POSE_DIM


@pytest.fixture(scope="module")
def data():
  return synthetic.trajectories(512, seed=0), synthetic.trajectories(256, seed=1)


@pytest.fixture(scope="module")
def tok(data):
  return fast.fit(data[0], fast.get_config("tiny"))


def _channel_bound(tokenizer: fast.FastTokenizer) -> np.ndarray:
  """Worst-case error [D] of one encoded channel value: rounding moves each of the T coefficients by at
  most 0.5 / scale (normalized units); the orthonormal inverse DCT keeps the error vector's norm, and
  one sample is at most that norm, sqrt(T) * 0.5 / scale."""
  return math.sqrt(T) * 0.5 / tokenizer.config.scales * tokenizer.halfrange


# -- config ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("field, value", [
    ("representation", "polar"), ("scale", 0.0), ("scale", 1e6), ("vocab_size", 8),
    ("vocab_size", 10**6), ("vocab_size", 512.0), ("quantile_low", 0.5), ("quantile_high", 0.4),
    ("min_frequency", 0), ("alphabet_margin", -0.1), ("min_halfrange", 0.0), ("min_chord", -1.0),
    ("bpe", 1),
])
def test_config_validation_names_field(field, value):
  with pytest.raises(ValueError, match=f"FastConfig.{field}: expected .*got {value!r}"):
    fast.FastConfig(**{field: value})


@pytest.mark.parametrize("value", [(1.0, 2.0), (1.0, 1.0, 0.0), (1.0, 1.0, 1e4), (1.0, 1.0, "2")])
def test_dim_scale_validation_names_the_expected_length(value):
  with pytest.raises(ValueError, match=r"FastConfig.dim_scale: expected \(\) or 3 numbers in \[0.01, 100\]"):
    fast.FastConfig(dim_scale=value)
  with pytest.raises(ValueError, match=r"expected \(\) or 2 numbers"):
    fast.FastConfig(representation="delta_xy", dim_scale=(1.0, 1.0, 2.0))


def test_presets_and_overrides():
  assert fast.get_config("paper").vocab_size == 2048
  assert fast.get_config("tiny").vocab_size <= fast.get_config("small").vocab_size
  assert fast.get_config("tiny", scale=20.0).scale == 20.0
  with pytest.raises(ValueError, match="preset"):
    fast.get_config("huge")
  with pytest.raises(ValueError, match="unknown FastConfig field"):
    fast.get_config("tiny", scal=3.0)


def test_fit_rejects_too_small_vocab(data):
  with pytest.raises(ValueError, match="vocab_size: expected >= the alphabet"):
    fast.fit(data[0], fast.FastConfig(scale=200.0, vocab_size=64))


@pytest.mark.parametrize("bad", [np.zeros((4, 8, 2)), np.zeros((8, 3)), np.full((4, 8, 3), np.nan)])
def test_fit_rejects_malformed_trajectories(bad):
  with pytest.raises(ValueError, match="trajectories"):
    fast.fit(bad, fast.FastConfig())


# -- the numeric path ------------------------------------------------------------------------------


def test_dct_matrix_is_scipy_orthonormal_dct2():
  m = fast.dct_matrix(T)
  np.testing.assert_allclose(m, scipy.fft.dct(np.eye(T), norm="ortho", axis=0), atol=1e-12)
  np.testing.assert_allclose(m @ m.T, np.eye(T), atol=1e-12)


@pytest.mark.parametrize("rep", fast.REPRESENTATIONS)
def test_representation_inverts_exactly(rep, data):
  traj = data[0][:64].astype(np.float64)
  back = fast.from_representation(fast.to_representation(traj, rep), rep, min_chord=0.25)
  np.testing.assert_allclose(back[..., :2], traj[..., :2], atol=1e-9)
  if not rep.endswith("_xy"):
    np.testing.assert_allclose(back[..., 2], traj[..., 2], atol=1e-9)


@pytest.mark.parametrize("steps, atol", [([4.0] * 8, 1e-9), ([6.0, 5.0, 4.2, 3.5, 2.6, 2.0, 1.2, 0.9], 1e-3)])
def test_heading_from_path_on_circular_arc(steps, atol):
  # Poses on a circle of radius 15 m (left turn, up to ~2 rad), equally spaced (exact) or slowing down
  # (chord lengths stand in for arc lengths: close).
  theta = np.cumsum(steps) / 15.0
  xy = np.stack([15.0 * np.sin(theta), 15.0 * (1 - np.cos(theta))], -1)[None]
  np.testing.assert_allclose(fast.heading_from_path(xy, 0.25)[0], theta, atol=atol)


def test_heading_from_path_holds_when_standing_or_backwards():
  xy = np.zeros((1, T, 2))
  xy[0, :3, 0] = [1.0, 2.0, 2.05]  # moves, then creeps 5 cm, then stands
  xy[0, 3:, 0] = 2.05
  xy[0, 5, 0] = 1.7  # a 35 cm "reverse" blip of quantization noise
  np.testing.assert_allclose(fast.heading_from_path(xy, 0.25), 0.0, atol=1e-12)


@pytest.mark.parametrize("rep", fast.REPRESENTATIONS)
def test_round_trip_within_rounding_bound(rep, data):
  train, test = data
  tk = fast.fit(train, fast.get_config("tiny", representation=rep))
  ints, clipped = tk.quantize(test)
  rec = tk.dequantize(ints)[~clipped].astype(np.float64)
  exact = fast.to_representation(test[~clipped], rep)
  err = np.abs(fast.to_representation(rec, rep) - exact)  # per channel, [B, T, D]
  assert clipped.mean() < 0.05
  assert np.all(err <= _channel_bound(tk) + 1e-6)


def test_round_trip_figures_default_and_fine_scale(data):
  """Measured figures on synthetic data: the default scale 10 stays well under the naive 24 tokens but
  leaves ~0.23 m ADE (the precision note of fast.py); scale 40 meets the issue's 0.1 m."""
  train, test = data
  default = fast.round_trip_errors(fast.fit(train, fast.get_config("tiny")), test)
  assert default["tokens_mean"] <= 16 and default["tokens_max"] <= fast.get_config("tiny").num_symbols
  assert default["ade_m"] < 0.35 and default["invalid_share"] == 0.0
  fine = fast.round_trip_errors(fast.fit(train, fast.get_config("tiny", scale=40.0)), test)
  assert fine["ade_m"] <= 0.1 and fine["tokens_mean"] <= 16


def test_standing_still_is_exact(tok):
  still = np.zeros((3, T, P), np.float32)
  ids, lengths = tok.encode_batch(still)
  rec, valid = tok.decode_batch(ids, lengths)
  assert valid.all()
  np.testing.assert_allclose(rec, 0.0, atol=1e-6)  # float64 DCT round-off only, not a quantization step


# -- tokens ----------------------------------------------------------------------------------------


def test_fit_and_encode_are_deterministic(data):
  train, test = data
  a = fast.fit(train, fast.get_config("tiny"))
  b = fast.get_config("tiny").create(train.copy())
  assert a.fingerprint == b.fingerprint
  ids_a, len_a = a.encode_batch(test)
  ids_b, len_b = b.encode_batch(test)
  np.testing.assert_array_equal(ids_a, ids_b)
  np.testing.assert_array_equal(len_a, len_b)
  np.testing.assert_array_equal(ids_a, a.encode_batch(test)[0])
  for i in range(5):
    assert a.encode(test[i]) == ids_a[i, :len_a[i]].tolist()


def test_fit_is_deterministic_across_processes(data):
  # BPE training runs in Rust with hash maps and threads: check a fresh interpreter learns the same merges.
  code = ("from dynvla_jax.actions import fast, synthetic; "
          "print(fast.fit(synthetic.trajectories(512, seed=0), fast.get_config('tiny')).fingerprint)")
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                       env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
  assert out.stdout.strip() == fast.fit(data[0], fast.get_config("tiny")).fingerprint


def test_every_id_in_vocab(tok, data):
  # Include trajectories far outside the training range: they clip to the alphabet, never leave it.
  wild = np.concatenate([data[1], 5.0 * data[1][:32], -data[1][:32]], axis=0)
  ids, lengths = tok.encode_batch(wild)
  used = np.arange(ids.shape[1])[None] < lengths[:, None]
  assert np.all(lengths >= 1)
  assert np.all((ids[used] >= 0) & (ids[used] < tok.num_tokens))
  assert tok.num_tokens <= tok.config.vocab_size
  assert np.all(ids[~used] == -1)
  _, clipped = tok.quantize(wild)
  assert clipped[len(data[1]):].any() and not clipped[:len(data[1])].mean() > 0.05


def test_decode_table_matches_tokenizers(tok, data):
  # The numpy decode table must agree with the tokenizers model's own token strings.
  ids, lengths = tok.encode_batch(data[1][:16])
  ints, _ = tok.quantize(data[1][:16])
  for b in range(16):
    text = "".join(tok.bpe.id_to_token(int(i)) for i in ids[b, :lengths[b]])
    assert [ord(c) - 0xE000 for c in text] == ints[b].tolist()


def test_batch_decode_matches_single(tok, data):
  ids, lengths = tok.encode_batch(data[1][:20])
  rec, valid = tok.decode_batch(ids, lengths)
  assert valid.all() and rec.dtype == np.float32 and rec.shape == (20, T, P)
  for b in range(20):
    one, ok = tok.decode(ids[b, :lengths[b]].tolist())
    assert ok
    np.testing.assert_array_equal(one, rec[b])


def _valid_ids(tok, data):
  ids, lengths = tok.encode_batch(data[1][:40])
  b = int(np.argmax(lengths >= 3))  # a sequence with at least 3 tokens
  return ids[b, :lengths[b]].tolist()


@pytest.mark.parametrize("case", ["empty", "negative", "too_big", "huge", "truncated", "too_long",
                                  "strings", "none", "fractional", "nested", "nan"])
def test_decode_garbage_falls_back(tok, data, case):
  ids = _valid_ids(tok, data)
  garbage = {
      "empty": [],
      "negative": ids[:-1] + [-1],
      "too_big": ids[:-1] + [tok.config.vocab_size],
      "huge": ids[:-1] + [10**30],
      "truncated": ids[:-1],
      "too_long": ids + ids[:1],
      "strings": ["a", "b"],
      "none": None,
      "fractional": [float(ids[0]) + 0.5] + ids[1:],
      "nested": [ids, ids],
      "nan": [float("nan")] * len(ids),
  }[case]
  traj, valid = tok.decode(garbage)
  assert valid is False
  np.testing.assert_array_equal(traj, fast.fallback_trajectory())
  assert traj.shape == (T, P) and traj.dtype == np.float32


def test_decode_batch_mixed_rows_and_lengths(tok, data):
  ids, lengths = tok.encode_batch(data[1][:6])
  bad = ids.copy()
  bad[1, 0] = tok.num_tokens + 3  # out of range
  bad_len = lengths.copy()
  bad_len[2] = max(lengths[2] - 1, 0)  # truncated
  bad_len[3] = 0  # empty
  bad[4, lengths[4]] = bad[4, 0]  # one token too many, only seen when the full width is read
  bad_len[4] = lengths[4] + 1
  rec, valid = tok.decode_batch(bad, bad_len)
  np.testing.assert_array_equal(valid, [True, False, False, False, False, True])
  np.testing.assert_array_equal(rec[1:5], 0.0)
  good, _ = tok.decode_batch(ids, lengths)
  np.testing.assert_array_equal(rec[[0, 5]], good[[0, 5]])
  # Malformed arrays never raise either.
  for junk_ids, junk_len in [(np.zeros((2, 3, 4)), None), (ids, lengths[:2]), ([["x"]], None)]:
    r, v = tok.decode_batch(junk_ids, junk_len)
    assert not v.any() and np.all(r == 0.0)


# -- persistence -----------------------------------------------------------------------------------


def test_save_load_round_trip(tok, data, tmp_path):
  tok.save(tmp_path / "tk")
  assert sorted(os.listdir(tmp_path / "tk")) == [fast.BPE_FILE, fast.META_FILE]
  back = fast.load(tmp_path / "tk")
  assert back.fingerprint == tok.fingerprint and back.config == tok.config
  ids, lengths = tok.encode_batch(data[1])
  ids2, lengths2 = back.encode_batch(data[1])
  np.testing.assert_array_equal(ids, ids2)
  np.testing.assert_array_equal(lengths, lengths2)
  np.testing.assert_array_equal(tok.decode_batch(ids, lengths)[0], back.decode_batch(ids, lengths)[0])


def test_without_bpe_one_token_per_symbol(tok, data, tmp_path):
  """bpe=False: ids are the alphabet's symbols, every trajectory is T * D ids, the numeric round trip
  is the BPE tokenizer's (BPE only regroups symbols), and it saves and loads like the BPE one."""
  plain = fast.fit(data[0], fast.get_config("tiny", bpe=False))
  assert plain.num_tokens == plain.vocab_size == plain.alphabet_size < tok.vocab_size == 512
  np.testing.assert_array_equal(plain.token_lengths, 1)
  ids, lengths = plain.encode_batch(data[1])
  np.testing.assert_array_equal(lengths, T * P)
  np.testing.assert_array_equal(ids, plain.quantize(data[1])[0])  # id = symbol
  traj, valid = plain.decode_batch(ids, lengths)
  assert valid.all()
  bpe_ids, bpe_lengths = tok.encode_batch(data[1])
  assert bpe_lengths.mean() < T * P
  np.testing.assert_allclose(traj, tok.decode_batch(bpe_ids, bpe_lengths)[0], atol=1e-6)
  assert not plain.decode_batch(ids[:, :-1])[1].any()  # one symbol short: invalid, as with BPE
  plain.save(tmp_path / "plain")
  back = fast.load(tmp_path / "plain")
  assert back.config.bpe is False and back.fingerprint == plain.fingerprint != tok.fingerprint


def test_dim_scale_refines_one_dimension_only(data, tmp_path):
  """dim_scale=(1, 1, 4): the heading channel's rounding step is 4x finer (its error bound too), the
  position channels quantize exactly as without it, standing still stays exact, and the multipliers
  are part of the saved identity (while leaving them out keeps the old fingerprint)."""
  train, test = data
  plain = fast.fit(train, fast.get_config("tiny", bpe=False))
  fine = fast.fit(train, fast.get_config("tiny", bpe=False, dim_scale=[1, 1, 4]))  # a JSON list is accepted
  assert fine.config.dim_scale == (1.0, 1.0, 4.0)
  np.testing.assert_allclose(fine.config.scales, plain.config.scale * np.array([1.0, 1.0, 4.0]))
  ints, clipped = fine.quantize(test)
  ok = ~clipped & ~plain.quantize(test)[1]
  exact = fast.to_representation(test[ok], "delta")
  err = {name: np.abs(fast.to_representation(t.dequantize(t.quantize(test)[0])[ok].astype(np.float64), "delta")
                      - exact) for name, t in (("plain", plain), ("fine", fine))}
  assert np.all(err["fine"] <= _channel_bound(fine) + 1e-6)
  assert _channel_bound(fine)[2] == pytest.approx(_channel_bound(plain)[2] / 4)
  assert err["fine"][..., 2].mean() < 0.5 * err["plain"][..., 2].mean()
  ints_plain = plain.quantize(test)[0].reshape(-1, T, 3)
  np.testing.assert_array_equal((ints.reshape(-1, T, 3) + fine.min_int)[..., :2],
                                (ints_plain + plain.min_int)[..., :2])  # x, y coefficients unchanged
  assert fine.alphabet_size > plain.alphabet_size
  still = np.zeros((1, T, P), np.float32)
  np.testing.assert_allclose(fine.dequantize(fine.quantize(still)[0]), still, atol=1e-9)
  fine.save(tmp_path / "fine")
  back = fast.load(tmp_path / "fine")
  assert back.config == fine.config and back.fingerprint == fine.fingerprint != plain.fingerprint
  plain.save(tmp_path / "plain")
  assert "dim_scale" not in json.loads((tmp_path / "plain" / fast.META_FILE).read_text())["config"]
  assert json.loads((tmp_path / "fine" / fast.META_FILE).read_text())["config"]["dim_scale"] == [1.0, 1.0, 4.0]


def test_load_rejects_missing_and_tampered(tok, tmp_path):
  with pytest.raises(ValueError, match="cannot load a FAST tokenizer"):
    fast.load(tmp_path / "nothing")
  tok.save(tmp_path / "tk")
  meta_path = tmp_path / "tk" / fast.META_FILE
  meta = json.loads(meta_path.read_text())
  meta["halfrange"][0] *= 2.0
  meta_path.write_text(json.dumps(meta))
  with pytest.raises(ValueError, match="fingerprint mismatch"):
    fast.load(tmp_path / "tk")
  (tmp_path / "tk" / fast.BPE_FILE).write_text("{not json")
  with pytest.raises(ValueError, match=fast.BPE_FILE):
    fast.load(tmp_path / "tk")


# -- property test ---------------------------------------------------------------------------------


@st.composite
def smooth_trajectories(draw):
  """One kinematic rollout at 10 Hz: speed, acceleration, curvature and its rate drawn freely."""
  v = draw(st.floats(0.0, 20.0))
  accel = draw(st.floats(-6.0, 3.0))
  kappa = draw(st.floats(-0.08, 0.08))
  kappa_rate = draw(st.floats(-0.04, 0.04))
  x = y = th = 0.0
  out = []
  for k in range(40):
    v = max(v + accel * 0.1, 0.0)
    th += v * (kappa + kappa_rate * k * 0.1) * 0.1
    x += v * math.cos(th) * 0.1
    y += v * math.sin(th) * 0.1
    if k % 5 == 4:
      out.append((x, y, th))
  return np.array(out, np.float32)


@pytest.fixture(scope="module")
def prop_tok():
  return fast.fit(synthetic.trajectories(1024, seed=3), fast.get_config("tiny"))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(traj=smooth_trajectories())
def test_property_smooth_round_trip(prop_tok, traj):
  ids = prop_tok.encode(traj)
  assert 1 <= len(ids) <= prop_tok.config.num_symbols
  assert all(0 <= i < prop_tok.config.vocab_size for i in ids)
  rec, valid = prop_tok.decode(ids)
  assert valid and np.all(np.isfinite(rec))
  # Decoding then encoding again is the identity on ids (the decoded trajectory is on the grid).
  assert prop_tok.encode(rec) == ids
  _, clipped = prop_tok.quantize(traj[None])
  if not clipped[0]:
    rep = prop_tok.config.representation
    err = np.abs(fast.to_representation(rec[None], rep) - fast.to_representation(traj[None], rep))
    assert np.all(err <= _channel_bound(prop_tok) + 1e-5)
