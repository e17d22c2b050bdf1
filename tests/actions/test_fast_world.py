"""FAST round trip on the world's own trajectories (dynvla_jax.world.dataset; Pertsch et al. 2025).

Generating scenes compiles the world's renderers (~45 s on two shared CPU cores when this module runs
alone; shared with the world tests in a full run, which use the same session config from
``tests/conftest.py``), so it generates one small set once and is marked slow (``pytest -m "not slow"``
leaves it out). It skips if the dataset module is missing.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynvla_jax.actions import fast

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def world(tiny_world_cfg):
  # tests/conftest.py's session world config: its compiled generator is shared with the world tests.
  dataset = pytest.importorskip("dynvla_jax.world.dataset")
  cfg = tiny_world_cfg
  train = np.asarray(dataset.generate(cfg, "train", 0, cfg.num_train).trajectory)
  test = np.asarray(dataset.generate(cfg, "test", 0, cfg.num_test).trajectory)
  return train.astype(np.float32), test.astype(np.float32)


def test_world_round_trip_within_bound(world):
  train, test = world
  assert train.shape[1:] == (fast.HORIZON, fast.POSE_DIM) and np.all(np.isfinite(train))
  tok = fast.fit(train, fast.get_config("tiny"))
  ints, clipped = tok.quantize(test)
  rec = tok.dequantize(ints)[~clipped]
  rep = tok.config.representation
  err = np.abs(fast.to_representation(rec, rep) - fast.to_representation(test[~clipped], rep))
  bound = math.sqrt(fast.HORIZON) * 0.5 / tok.config.scale * tok.halfrange
  assert np.all(err <= bound + 1e-5)
  res = fast.round_trip_errors(tok, test)
  assert res["invalid_share"] == 0.0 and res["clipped_share"] <= 0.1
  assert res["tokens_mean"] < 24 and res["tokens_max"] <= tok.config.num_symbols
  # Scale 10 leaves a ~0.2 m floor on the world (module docstring of fast.py); finer scales meet 0.1 m.
  assert res["ade_m"] < 0.4
  fine = fast.round_trip_errors(fast.fit(train, fast.get_config("tiny", scale=40.0)), test)
  assert fine["ade_m"] <= 0.1
