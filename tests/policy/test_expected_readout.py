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

B = 4


@pytest.fixture(scope="module")
def setup():
  """A random policy over FAST without BPE (one id per symbol, id i = symbol i)."""
  tok = fast.fit(synthetic.trajectories(512, seed=0), fast.get_config("tiny", bpe=False))
  vocab = vocab_lib.Vocab.create(dt.TokenizerConfig(), tok, len(text.WORDS), horizon=1)
  cfg = policy_lib.PolicyConfig(image_size=(32, 64), patch_size=16, text_len=text.MAX_WORDS + 1,
                                vocab_size=vocab.size, max_len=vocab.max_len, **policy_lib.VARIANTS["mu"])
  params = policy_lib.init_jit(cfg, jax.random.key(0))
  rng = np.random.default_rng(0)
  obs = planner_lib.Observation(images=rng.integers(0, 256, (B, 2, 32, 64, 3), dtype=np.uint8),
                                instruction=rng.integers(1, len(text.WORDS), (B, text.MAX_WORDS)).astype(np.int32),
                                ego_state=rng.normal(size=(B, 5)).astype(np.float32))
  return tok, vocab, cfg, params, obs


def _generate(setup, fn, config, key=0):
  _, vocab, cfg, params, obs = setup
  model = policy_lib.Policy(cfg)
  txt = planner_lib.text_ids(vocab, jnp.asarray(obs.instruction))
  f = jax.jit(lambda p, i, t, e, k: fn(model, p, vocab, i, t, e, k, config))
  return f(params, jnp.asarray(obs.images), txt, jnp.asarray(obs.ego_state), jax.random.key(key))


def test_action_mean_is_the_teacher_forced_mean_over_the_action_ids(setup):
  _, vocab, cfg, params, obs = setup
  gen = _generate(setup, decoding.generate, decoding.DecodeConfig(temperature=1.0, constrained=True), key=3)
  txt = planner_lib.text_ids(vocab, jnp.asarray(obs.instruction))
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
  greedy = decoding.DecodeConfig()
  a, b = _generate(setup, decoding.generate, greedy), _generate(setup, decoding.generate_recompute, greedy)
  np.testing.assert_allclose(np.asarray(a.action_mean), np.asarray(b.action_mean), atol=1e-3)


def _encoded(setup, n=B):
  """Sequences holding the FAST ids of synthetic plans (format valid), as a ``Generation``."""
  tok, vocab = setup[0], setup[1]
  ids, lengths = tok.encode_batch(synthetic.trajectories(n, seed=3))
  assert np.all(lengths == tok.config.num_symbols)
  slot = np.arange(vocab.num_dyn_tokens) % vocab.tokens_per_step
  dyn = np.broadcast_to(np.asarray(vocab.dyn_low)[slot], (n, vocab.num_dyn_tokens))
  y, _ = vocab.targets(dyn, ids, lengths)
  return ids, y


def _plan(setup, y, mean, channels):
  tok, vocab = setup[0], setup[1]
  gen = decoding.Generation(tokens=jnp.asarray(y), logps=jnp.zeros(y.shape), length=jnp.full(len(y), y.shape[1]),
                            action_mean=jnp.asarray(mean, jnp.float32))
  return jax.device_get(planner_lib.decode_plan(vocab, fast_jax.tables(tok), gen,
                                                expected_channels=channels))


def test_expected_channels_replace_only_their_coefficients(setup):
  tok, vocab = setup[0], setup[1]
  ids, y = _encoded(setup)
  a0, n, d = vocab.action_start, tok.config.num_symbols, tok.config.dims
  chosen = np.zeros(y.shape, np.float32)
  chosen[:, a0:a0 + n] = ids
  argmax = _plan(setup, y, chosen, ())
  assert argmax.valid.all()
  # Means equal to the chosen ids: the same plan as reading the ids.
  np.testing.assert_allclose(_plan(setup, y, chosen, (1, 2)).trajectory, argmax.trajectory, atol=1e-5)
  # Half a rounding step up in the heading channel: only the heading moves, by that coefficient change.
  half = chosen.copy()
  half[:, a0 + 2:a0 + n:d] += 0.5
  out = _plan(setup, y, half, (1, 2))
  np.testing.assert_array_equal(out.tokens, argmax.tokens)
  assert out.valid.all()
  np.testing.assert_allclose(out.trajectory[..., :2], argmax.trajectory[..., :2], atol=1e-5)
  want = fast_jax.dequantize(fast_jax.tables(tok), jnp.asarray(half[:, a0:a0 + n]))
  np.testing.assert_allclose(out.trajectory, np.asarray(want), atol=1e-4)
  assert np.abs(out.trajectory[..., 2] - argmax.trajectory[..., 2]).max() > 1e-3
  # The same shift in a channel that is not named changes nothing.
  np.testing.assert_allclose(_plan(setup, y, half, (0, 1)).trajectory, argmax.trajectory, atol=1e-5)


def test_a_planner_with_the_expected_readout_keeps_the_ids_and_the_forward_channel(setup):
  tok, vocab, cfg, params, obs = setup
  tables = fast_jax.tables(tok)
  ids_only = planner_lib.Planner(cfg, params, vocab, tables, decoding.DecodeConfig(constrained=True))
  soft = planner_lib.Planner(cfg, params, vocab, tables,
                             decoding.DecodeConfig(constrained=True, expected_channels=(1, 2)))
  a, b = ids_only.plan(obs), soft.plan(obs)
  assert a.valid.all() and b.valid.all()
  for f in ("tokens", "logps", "valid", "length"):
    np.testing.assert_array_equal(getattr(b, f), getattr(a, f), err_msg=f)
  # Delta representation: x sums the forward channel alone, which both read from the ids.
  np.testing.assert_allclose(b.trajectory[..., 0], a.trajectory[..., 0], atol=1e-4)
  assert np.abs(b.trajectory[..., 1:] - a.trajectory[..., 1:]).max() > 1e-3
  np.testing.assert_array_equal(soft.redecode(b.tokens, obs.ego_state).trajectory, a.trajectory)  # ids alone


def test_expected_readout_errors_name_the_problem(setup):
  tok, vocab, cfg, params, _ = setup
  with pytest.raises(ValueError, match="distinct channel indices"):
    decoding.DecodeConfig(expected_channels=(1, 1))
  with pytest.raises(ValueError, match=r"channels in \[0, 3\)"):
    planner_lib.Planner(cfg, params, vocab, fast_jax.tables(tok), decoding.DecodeConfig(expected_channels=(3,)))
  bpe = fast.fit(synthetic.trajectories(512, seed=0), fast.get_config("tiny"))
  bpe_vocab = vocab_lib.Vocab.create(dt.TokenizerConfig(), bpe, len(text.WORDS), horizon=1)
  with pytest.raises(ValueError, match="needs FAST without BPE"):
    planner_lib.check_expected_readout(bpe_vocab, fast_jax.tables(bpe), (1, 2))
  _, y = _encoded(setup, 1)
  gen = decoding.Generation(tokens=jnp.asarray(y), logps=jnp.zeros(y.shape), length=jnp.full(1, y.shape[1]))
  with pytest.raises(ValueError, match="needs Generation.action_mean"):
    planner_lib.decode_plan(vocab, fast_jax.tables(tok), gen, expected_channels=(1,))
