"""FAST round trip on the world's own trajectories (dynvla_jax.world.dataset; Pertsch et al. 2025).

Generating scenes compiles the world's renderers, tens of seconds on two CPU cores, so this module
generates one small batch per split once and is marked slow. It skips while the dataset module does
not exist yet.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynvla_jax.actions import fast

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def world():
  dataset = pytest.importorskip("dynvla_jax.world.dataset")
  from dynvla_jax.world import config as wconfig

  cfg = wconfig.get_world_config("tiny")
  n = cfg.gen_batch  # one compiled call per split
  train = np.concatenate([np.asarray(dataset.generate(cfg, "train", start=s, size=n).trajectory)
                          for s in range(0, 4 * n, n)])
  test = np.asarray(dataset.generate(cfg, "test", start=0, size=n).trajectory)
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
