"""The CoT-design stand-ins: meta-action tokens from hand-made plans, BEV grid pooling, their layouts."""

import numpy as np
import pytest

from dynvla_jax.policy import cot
from dynvla_jax.stages import sft


def _plan(speed_end, heading=0.0, lateral=0.0, v0=10.0):
  """A straight-ish plan whose last 0.5 s segment runs at ``speed_end`` and ends at (., lateral, heading)."""
  x = np.cumsum(np.full(8, v0 * 0.5))
  x[-1] = x[-2] + speed_end * 0.5
  traj = np.stack([x, np.linspace(0, lateral, 8), np.linspace(0, heading, 8)], -1)
  return traj, np.array([v0, 0.0, 0.0, 0.0, 0.0])


@pytest.mark.parametrize("speed_end,heading,lateral,expected", [
    (10.0, 0.0, 0.0, ("keep", "straight")),
    (0.2, 0.0, 0.0, ("stop", "straight")),
    (6.0, 0.6, 3.0, ("decelerate", "turn_left")),
    (13.0, -0.6, -3.0, ("accelerate", "turn_right")),
    (10.0, 0.05, 3.5, ("keep", "lane_change_left")),
    (10.0, -0.05, -3.5, ("keep", "lane_change_right")),
])
def test_meta_tokens(speed_end, heading, lateral, expected):
  traj, ego = _plan(speed_end, heading, lateral)
  ids = cot.meta_tokens(traj[None], ego[None])[0]
  speed, direction = expected
  assert ids.tolist() == [cot.SPEED_CLASSES.index(speed),
                          len(cot.SPEED_CLASSES) + cot.DIRECTION_CLASSES.index(direction)]
  low, high = cot.MetaLayout().token_range()
  assert np.all((ids >= low) & (ids < high))


def test_bev_tokens_keep_small_objects_and_the_road_elsewhere():
  bev = np.zeros((1, 16, 16), np.uint8)  # non-drivable
  bev[:, :, 4:12] = 1  # drivable band
  bev[:, 0:2, 4:6] = 3  # a vehicle covering 4 of the 16 cells of grid cell (0, 1) (25% >= 12.5%)
  bev[:, 8, 8] = 4  # one pedestrian pixel in cell (2, 2): 1/16 < 12.5%, the road wins
  tok = cot.bev_tokens(bev, grid=4)
  assert tok.shape == (1, 16)
  grid = tok[0].reshape(4, 4)
  assert grid[0, 1] == 3 and grid[2, 2] == 1 and grid[0, 0] == 0 and grid[3, 2] == 1
  with pytest.raises(ValueError, match="divisible by grid=5"):
    cot.bev_tokens(bev, grid=5)


def test_sft_config_cot_modes():
  assert sft.get_config("tiny", cot="meta").k == 1 and sft.get_config("tiny", cot="none").k == 0
  assert sft.get_config("tiny", cot="bev", bev_grid=4).cot_layout({}).num_tokens == 16
  with pytest.raises(ValueError, match="bev_grid"):
    sft.get_config("tiny", cot="bev", bev_grid=5)
  with pytest.raises(ValueError, match="SFTConfig.cot"):
    sft.get_config("tiny", cot="pictures")
