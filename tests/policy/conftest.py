"""Fixtures of the readout tests (expected coefficients, the forward quantile): ``tok``, FAST without
BPE, and ``policy``, a random policy over it (``common.random_policy``)."""

import pytest

from dynvla_jax.actions import fast, synthetic
from tests.policy import common

B = 4  # observations of the random policy


@pytest.fixture(scope="module")
def tok():
  """FAST without BPE (one id per symbol, id i = symbol i)."""
  return fast.fit(synthetic.trajectories(512, seed=0), fast.get_config("tiny", bpe=False))


@pytest.fixture(scope="module")
def policy(tok):
  return common.random_policy(tok, B)
