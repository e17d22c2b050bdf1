"""The expected readout (``DecodeConfig.expected_channels``): the model's expected DCT coefficient of the
named FAST channels replaces the chosen id's, and nothing else changes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynvla_jax.actions import fast, fast_jax, synthetic
from dynvla_jax.models import dynamics_tokenizer as dt
from dynvla_jax.models import policy as policy_lib
from dynvla_jax.policy import decoding, planner as planner_lib, vocab as vocab_lib
from dynvla_jax.world import text
from tests.policy import common
from tests.policy.conftest import B

EXPECTED = (1, 2)  # lateral and heading


def test_action_mean_is_the_teacher_forced_mean_over_the_action_ids(policy):
  vocab, cfg, params, obs, txt = policy
  sample = decoding.DecodeConfig(temperature=1.0, constrained=True, expected_channels=EXPECTED)
  gen = common.run(decoding.generate, policy, sample, key=3)
  logits = jax.jit(lambda p, t: policy_lib.Policy(cfg).apply({"params": p}, jnp.asarray(obs.images), txt,
                                                             jnp.asarray(obs.ego_state), t))(params, gen.tokens)
  lo = np.asarray(logits, np.float64)[..., vocab.action_offset:vocab.action_offset + vocab.num_actions]
  p = np.exp(lo - lo.max(-1, keepdims=True))
  want = (p / p.sum(-1, keepdims=True)) @ np.arange(vocab.num_actions)
  live = np.arange(vocab.max_len)[None] < np.asarray(gen.length)[:, None]
  mean = np.asarray(gen.action_mean)
  np.testing.assert_allclose(mean[live], want[live], atol=1e-3)
  assert np.all(mean[~live] == 0.0)
  assert 0.5 < mean[live].std()  # a random policy's means spread over the ids: the test can tell them apart
  greedy = decoding.DecodeConfig(expected_channels=EXPECTED)
  a, b = common.run(decoding.generate, policy, greedy), common.run(decoding.generate_recompute, policy, greedy)
  np.testing.assert_allclose(np.asarray(a.action_mean), np.asarray(b.action_mean), atol=1e-3)
  # Without the readout nothing reads the means, and the decode loop does not compute them.
  assert common.run(decoding.generate, policy, decoding.DecodeConfig()).action_mean is None


def _encoded(tok, vocab, n=B):
  """The FAST ids of synthetic plans and sequences holding them (format valid)."""
  ids, lengths = tok.encode_batch(synthetic.trajectories(n, seed=3))
  assert np.all(lengths == tok.config.num_symbols)
  slot = np.arange(vocab.num_dyn_tokens) % vocab.tokens_per_step
  dyn = np.broadcast_to(np.asarray(vocab.dyn_low)[slot], (n, vocab.num_dyn_tokens))
  y, _ = vocab.targets(dyn, ids, lengths)
  return ids, y


def _plan(tok, vocab, y, mean, channels):
  gen = decoding.Generation(tokens=jnp.asarray(y), logps=jnp.zeros(y.shape), length=jnp.full(len(y), y.shape[1]),
                            action_mean=jnp.asarray(mean, jnp.float32))
  return jax.device_get(planner_lib.decode_plan(vocab, fast_jax.tables(tok), gen,
                                                expected_channels=channels))


def test_expected_channels_replace_only_their_coefficients(tok, policy):
  vocab = policy[0]
  ids, y = _encoded(tok, vocab)
  a0, n, d = vocab.action_start, tok.config.num_symbols, tok.config.dims
  chosen = np.zeros(y.shape, np.float32)
  chosen[:, a0:a0 + n] = ids
  argmax = _plan(tok, vocab, y, chosen, ())
  assert argmax.valid.all()
  # Means equal to the chosen ids: the same plan as reading the ids.
  np.testing.assert_allclose(_plan(tok, vocab, y, chosen, (1, 2)).trajectory, argmax.trajectory, atol=1e-5)
  # Half a rounding step up in the heading channel: only the heading moves, by that coefficient change.
  half = chosen.copy()
  half[:, a0 + 2:a0 + n:d] += 0.5
  out = _plan(tok, vocab, y, half, (1, 2))
  np.testing.assert_array_equal(out.tokens, argmax.tokens)
  assert out.valid.all()
  np.testing.assert_allclose(out.trajectory[..., :2], argmax.trajectory[..., :2], atol=1e-5)
  want = fast_jax.dequantize(fast_jax.tables(tok), jnp.asarray(half[:, a0:a0 + n]))
  np.testing.assert_allclose(out.trajectory, np.asarray(want), atol=1e-4)
  assert np.abs(out.trajectory[..., 2] - argmax.trajectory[..., 2]).max() > 1e-3
  # The same shift in a channel that is not named changes nothing.
  np.testing.assert_allclose(_plan(tok, vocab, y, half, (0, 1)).trajectory, argmax.trajectory, atol=1e-5)


def test_a_planner_with_the_expected_readout_keeps_the_ids_and_the_forward_channel(tok, policy):
  vocab, cfg, params, obs, _ = policy
  tables = fast_jax.tables(tok)
  ids_only = planner_lib.Planner(cfg, params, vocab, tables, decoding.DecodeConfig(constrained=True))
  soft = planner_lib.Planner(cfg, params, vocab, tables,
                             decoding.DecodeConfig(constrained=True, expected_channels=EXPECTED))
  a, b = ids_only.plan(obs), soft.plan(obs)
  assert a.valid.all() and b.valid.all()
  for f in ("tokens", "logps", "valid", "length"):
    np.testing.assert_array_equal(getattr(b, f), getattr(a, f), err_msg=f)
  # Delta representation: x sums the forward channel alone, which both read from the ids.
  np.testing.assert_allclose(b.trajectory[..., 0], a.trajectory[..., 0], atol=1e-4)
  assert np.abs(b.trajectory[..., 1:] - a.trajectory[..., 1:]).max() > 1e-3
  np.testing.assert_array_equal(soft.redecode(b.tokens, obs.ego_state).trajectory, a.trajectory)  # ids alone


def test_expected_readout_errors_name_the_problem(tok, policy):
  vocab, cfg, params, _, _ = policy
  with pytest.raises(ValueError, match="distinct channel indices"):
    decoding.DecodeConfig(expected_channels=(1, 1))
  with pytest.raises(ValueError, match=r"channels in \[0, 3\)"):
    planner_lib.Planner(cfg, params, vocab, fast_jax.tables(tok), decoding.DecodeConfig(expected_channels=(3,)))
  bpe = fast.fit(synthetic.trajectories(512, seed=0), fast.get_config("tiny"))
  bpe_vocab = vocab_lib.Vocab.create(dt.TokenizerConfig(), bpe, len(text.WORDS), horizon=1)
  with pytest.raises(ValueError, match="needs FAST without BPE"):
    planner_lib.check_expected_readout(bpe_vocab, fast_jax.tables(bpe), EXPECTED)
  _, y = _encoded(tok, vocab, 1)
  gen = decoding.Generation(tokens=jnp.asarray(y), logps=jnp.zeros(y.shape), length=jnp.full(1, y.shape[1]))
  with pytest.raises(ValueError, match="needs Generation.action_mean"):
    planner_lib.decode_plan(vocab, fast_jax.tables(tok), gen, expected_channels=(1,))
