"""The risk-averse speed readout (``DecodeConfig.forward_quantile``): the first action id is the
q-quantile of the model's distribution over the action ids, every other token stays greedy."""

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


def _teacher_forced(policy, tokens):
  vocab, cfg, params, obs, txt = policy
  f = jax.jit(lambda p, t: policy_lib.Policy(cfg).apply({"params": p}, jnp.asarray(obs.images), txt,
                                                        jnp.asarray(obs.ego_state), t))
  return np.asarray(f(params, tokens), np.float64)


def test_the_first_action_id_is_the_quantile_and_the_rest_stays_greedy(policy):
  vocab, *_ = policy
  a0, lo, n = vocab.action_start, vocab.action_offset, vocab.num_actions
  first = {}
  for q in (0.1, 0.5, 0.9):
    config = decoding.DecodeConfig(forward_quantile=q)
    gen = common.run(decoding.generate, policy, config)
    tokens = np.asarray(gen.tokens)
    # The KV-cache decoder equals the recomputing reference token for token.
    np.testing.assert_array_equal(tokens, np.asarray(common.run(decoding.generate_recompute, policy, config).tokens))
    logits = _teacher_forced(policy, gen.tokens)  # position j predicts tokens[:, j]
    p = np.exp(logits[:, a0, lo:lo + n] - logits[:, a0, lo:lo + n].max(-1, keepdims=True))
    cdf = np.cumsum(p / p.sum(-1, keepdims=True), axis=-1)
    want = lo + np.argmax(cdf >= q - 1e-6, axis=-1)
    np.testing.assert_array_equal(tokens[:, a0], want)
    # Every other live position is the argmax given what came before; the log-probs are the model's.
    live = np.arange(vocab.max_len)[None] < np.asarray(gen.length)[:, None]
    greedy = (np.argmax(logits, -1) == tokens) | ~live
    greedy[:, a0] = True
    assert greedy.all()
    logp = logits - np.log(np.exp(logits - logits.max(-1, keepdims=True)).sum(-1, keepdims=True)) - logits.max(
        -1, keepdims=True)
    got = np.take_along_axis(logp, tokens[..., None], -1)[..., 0]
    np.testing.assert_allclose(np.asarray(gen.logps)[live], got[live], atol=1e-3)
    first[q] = tokens[:, a0]
  # A higher quantile never picks a lower (slower) id, and the random policy's spread tells them apart.
  assert np.all(first[0.1] <= first[0.5]) and np.all(first[0.5] <= first[0.9])
  assert np.any(first[0.1] < first[0.9])
  # Off, the speed id is the argmax (the tokens of plain greedy decoding).
  plain = np.asarray(common.run(decoding.generate, policy, decoding.DecodeConfig()).tokens)
  np.testing.assert_array_equal(plain, np.asarray(
      common.run(decoding.generate, policy, decoding.DecodeConfig(forward_quantile=0.0)).tokens))


def test_a_planner_with_a_low_quantile_picks_no_faster_speed_id(tok, policy):
  """Constrained (every plan decodes): a low quantile's speed id (the DC coefficient of the per-step
  forward motion) is at or below the argmax's wherever the argmax holds more than the mass below it
  (every row here), and lower in some; the plans stay valid."""
  vocab, cfg, params, obs, _ = policy
  tables = fast_jax.tables(tok)
  plain = planner_lib.Planner(cfg, params, vocab, tables, decoding.DecodeConfig(constrained=True)).plan(obs)
  low = planner_lib.Planner(cfg, params, vocab, tables,
                            decoding.DecodeConfig(constrained=True, forward_quantile=0.05)).plan(obs)
  assert plain.valid.all() and low.valid.all()
  a0 = vocab.action_start
  assert np.all(low.tokens[:, a0] <= plain.tokens[:, a0]) and np.any(low.tokens[:, a0] < plain.tokens[:, a0])


def test_forward_quantile_errors_name_the_problem(policy):
  vocab, cfg, params, _, _ = policy
  with pytest.raises(ValueError, match=r"forward_quantile: expected a float in \[0, 1\)"):
    decoding.DecodeConfig(forward_quantile=1.0)
  with pytest.raises(ValueError, match="expected temperature 0"):
    decoding.DecodeConfig(temperature=1.0, forward_quantile=0.2)
  bpe = fast.fit(synthetic.trajectories(512, seed=0), fast.get_config("tiny"))
  bpe_vocab = vocab_lib.Vocab.create(dt.TokenizerConfig(), bpe, len(text.WORDS), horizon=1)
  with pytest.raises(ValueError, match="forward_quantile: this readout needs FAST without BPE"):
    planner_lib.Planner(cfg, params, bpe_vocab, fast_jax.tables(bpe), decoding.DecodeConfig(forward_quantile=0.2))
