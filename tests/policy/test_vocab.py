"""The vocabulary layout and the Dynamics-CoT format: targets, the constrained mask and the parser agree."""

import jax.numpy as jnp
import numpy as np
import pytest

from dynvla_jax.actions import fast, synthetic
from dynvla_jax.models import dynamics_tokenizer as dt
from dynvla_jax.policy import vocab as vocab_lib
from dynvla_jax.world import text


@pytest.fixture(scope="module")
def fast_tok():
  return fast.fit(synthetic.trajectories(512, seed=0), fast.get_config("tiny"))


@pytest.fixture(scope="module")
def vocab(fast_tok):
  return vocab_lib.Vocab.create(dt.TokenizerConfig(), fast_tok, len(text.WORDS), horizon=2)


def _data(fast_tok, n=16, seed=3):
  rng = np.random.default_rng(seed)
  ego = rng.integers(0, 64, (n, 4, 4))
  env = rng.integers(64, 128, (n, 4, 4))
  dyn = np.concatenate([ego, env], axis=2).reshape(n, 32)  # k_max = 4 steps of 8
  ids, lengths = fast_tok.encode_batch(synthetic.trajectories(n, seed=seed))
  return dyn, ids, lengths


def test_layout_ranges_are_disjoint_and_cover_the_vocabulary(vocab, fast_tok):
  assert vocab.word_offset == len(vocab_lib.SPECIALS)
  assert vocab.dyn_offset == vocab.word_offset + len(text.WORDS)
  assert vocab.action_offset == vocab.dyn_offset + 128
  assert vocab.size == vocab.action_offset + fast_tok.config.vocab_size
  assert vocab.num_dyn_tokens == 16 and vocab.action_start == 19
  assert vocab.max_len == 19 + fast_tok.config.num_symbols + 1
  assert vocab_lib.Vocab.from_dict(vocab.to_dict()) == vocab


def test_fast_without_bpe_reserves_only_its_alphabet(fast_tok):
  plain = fast.fit(synthetic.trajectories(512, seed=0), fast.get_config("tiny", bpe=False))
  v = vocab_lib.Vocab.create(dt.TokenizerConfig(), plain, len(text.WORDS), horizon=2)
  assert v.num_actions == plain.alphabet_size < fast_tok.config.vocab_size
  assert v.size == v.action_offset + plain.alphabet_size and set(v.action_symbols) == {1}
  dyn, ids, lengths = _data(plain)
  y, _ = v.targets(dyn, ids, lengths)
  assert bool(jnp.all(v.parse(jnp.asarray(y))["valid_format"]))


@pytest.mark.parametrize("horizon", [0, 1, 2])
def test_targets_follow_the_format_and_parse_back(fast_tok, horizon):
  v = vocab_lib.Vocab.create(dt.TokenizerConfig(), fast_tok, len(text.WORDS), horizon=horizon)
  dyn, ids, lengths = _data(fast_tok)
  y, seg = v.targets(dyn, ids, lengths)
  assert y.shape == (16, v.max_len) and seg.shape == y.shape
  if horizon:
    assert np.all(y[:, 0] == vocab_lib.BOD) and np.all(y[:, 8 * horizon + 1] == vocab_lib.EOD)
    np.testing.assert_array_equal(y[:, 1:8 * horizon + 1] - v.dyn_offset, dyn[:, :8 * horizon])
    assert np.all(seg[:, :8 * horizon + 2] == 1)
  assert np.all(y[:, v.action_start - 1] == vocab_lib.BOA)
  rows = np.arange(16)
  assert np.all(y[rows, v.action_start + lengths] == vocab_lib.EOA)
  assert np.all((seg == 2).sum(1) == lengths + 2)  # BOA, the actions, EOA
  assert np.all(y[seg == 0] == vocab_lib.PAD)
  parsed = v.parse(jnp.asarray(y))
  assert bool(jnp.all(parsed["valid_format"]))
  np.testing.assert_array_equal(np.asarray(parsed["num_actions"]), lengths)
  np.testing.assert_array_equal(np.asarray(parsed["dynamics"]), dyn[:, :8 * horizon])
  acts = np.asarray(parsed["actions"])
  for b in range(16):
    np.testing.assert_array_equal(acts[b, :lengths[b]], ids[b, :lengths[b]])
    assert np.all(acts[b, lengths[b]:] == -1)


def test_parse_rejects_each_kind_of_malformed_sequence(vocab, fast_tok):
  dyn, ids, lengths = _data(fast_tok, n=1)
  y, _ = vocab.targets(dyn, ids, lengths)
  good = y[0]
  bad = []
  b = good.copy(); b[0] = vocab_lib.BOA; bad.append(b)  # noqa: E702  no BOD
  b = good.copy(); b[1] = vocab.dyn_offset + 100; bad.append(b)  # noqa: E702  env id in an ego slot
  b = good.copy(); b[5] = vocab.dyn_offset + 3; bad.append(b)  # noqa: E702  ego id in an env slot
  b = good.copy(); b[17] = vocab_lib.BOA; bad.append(b)  # noqa: E702  no EOD
  b = good.copy(); b[19] = vocab_lib.EOA; bad.append(b)  # noqa: E702  zero action tokens
  b = good.copy(); b[19 + lengths[0]] = vocab_lib.PAD; bad.append(b)  # noqa: E702  no EOA at all
  b = good.copy(); b[19] = vocab.dyn_offset; bad.append(b)  # noqa: E702  a dynamics id among the actions
  parsed = vocab.parse(jnp.asarray(np.stack([good] + bad)))
  assert np.asarray(parsed["valid_format"]).tolist() == [True] + [False] * len(bad)
  assert np.all(np.asarray(parsed["actions"])[1:] == -1)


def test_allowed_next_enforces_the_format_and_the_symbol_count(vocab):
  rem = jnp.asarray([24, 3, 0])
  at0 = np.asarray(vocab.allowed_next(jnp.asarray(0), rem))
  assert at0.sum(1).tolist() == [1, 1, 1] and np.all(at0[:, vocab_lib.BOD])
  slot_ego = np.asarray(vocab.allowed_next(jnp.asarray(1), rem))[0]
  assert slot_ego.sum() == 64 and slot_ego[vocab.dyn_offset:vocab.dyn_offset + 64].all()
  slot_env = np.asarray(vocab.allowed_next(jnp.asarray(5), rem))[0]
  assert slot_env.sum() == 64 and slot_env[vocab.dyn_offset + 64:vocab.dyn_offset + 128].all()
  first_action = np.asarray(vocab.allowed_next(jnp.asarray(vocab.action_start), rem))
  assert not first_action[:, vocab_lib.EOA].any()  # at least one action token
  later = np.asarray(vocab.allowed_next(jnp.asarray(vocab.action_start + 2), rem))
  sym = vocab.symbols_per_id()
  np.testing.assert_array_equal(later[1, vocab.action_offset:], (sym[vocab.action_offset:] >= 1)
                                & (sym[vocab.action_offset:] <= 3))
  assert later[2, vocab_lib.EOA] and later[2].sum() == 1  # nothing left to emit: only EOA
  assert not later[0, vocab_lib.EOA]


def test_bad_targets_raise_with_expected_and_got(vocab, fast_tok):
  dyn, ids, lengths = _data(fast_tok, n=2)
  with pytest.raises(ValueError, match="dynamics: expected shape"):
    vocab.targets(dyn[:, :8], ids, lengths)
  with pytest.raises(ValueError, match="token_range"):
    vocab.targets(dyn[:, ::-1].copy(), ids, lengths)  # env ids land in ego slots
  with pytest.raises(ValueError, match="lengths"):
    vocab.targets(dyn, ids, np.zeros(2, np.int32))
