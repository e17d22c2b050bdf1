"""The world and the scorer agree on the ego footprint.

(Scoring the world's own samples is left to experiments/score.py: generating even the tiny preset's
16 test samples takes about a minute on this machine, too long for this suite.)"""

from __future__ import annotations

import pytest

from dynvla_jax.metrics import geometry
from dynvla_jax.world import vehicle


def test_world_uses_the_same_pacifica():
  for name in ("EGO_LENGTH", "EGO_WIDTH", "EGO_WHEELBASE", "EGO_REAR_AXLE_TO_CENTER", "EGO_FRONT_LENGTH",
               "EGO_REAR_LENGTH"):
    assert getattr(vehicle, name) == pytest.approx(getattr(geometry, name), abs=1e-9), name
