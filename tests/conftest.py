"""Shared fixtures. Tests run on CPU with fixed PRNG keys; world batches are generated once per session."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_world_cfg():
  from dynvla_jax.world import config as wconfig
  return wconfig.get_world_config("tiny", gen_batch=16, num_train=64, num_val=16, num_test=32)


@pytest.fixture(scope="session")
def tiny_batch(tiny_world_cfg):
  """The first 16 test samples (two per family) of the tiny world."""
  from dynvla_jax.world import dataset
  return dataset.generate(tiny_world_cfg, "test", 0, 16)
