"""A random `mu` policy over a given FAST tokenizer and a batch of random observations, shared by the
decoding tests."""

import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax.models import dynamics_tokenizer as dt
from dynvla_jax.models import policy as policy_lib
from dynvla_jax.policy import planner as planner_lib, vocab as vocab_lib
from dynvla_jax.world import text


def random_policy(fast_tok, batch: int):
  """(vocab, policy config, params, observations [batch], text ids) with a K = 1 CoT."""
  vocab = vocab_lib.Vocab.create(dt.TokenizerConfig(), fast_tok, len(text.WORDS), horizon=1)
  cfg = policy_lib.PolicyConfig(image_size=(32, 64), patch_size=16, text_len=text.MAX_WORDS + 1,
                                vocab_size=vocab.size, max_len=vocab.max_len, **policy_lib.VARIANTS["mu"])
  params = policy_lib.init_jit(cfg, jax.random.key(0))
  rng = np.random.default_rng(0)
  obs = planner_lib.Observation(images=rng.integers(0, 256, (batch, 2, 32, 64, 3), dtype=np.uint8),
                                instruction=rng.integers(1, len(text.WORDS), (batch, text.MAX_WORDS)).astype(np.int32),
                                ego_state=rng.normal(size=(batch, 5)).astype(np.float32))
  txt = planner_lib.text_ids(vocab, jnp.asarray(obs.instruction))
  return vocab, cfg, params, obs, txt


def run(fn, setup, config, key=0):
  """``fn`` (``decoding.generate`` or a twin) jitted on ``random_policy``'s policy and observations."""
  vocab, cfg, params, obs, txt = setup
  model = policy_lib.Policy(cfg)
  f = jax.jit(lambda p, i, t, e, k: fn(model, p, vocab, i, t, e, k, config))
  return f(params, jnp.asarray(obs.images), txt, jnp.asarray(obs.ego_state), jax.random.key(key))
