"""Alternative chains of thought for the paper's CoT-design table (DynVLA Sec. 4, Table "CoT design").

The paper compares reasoning in Dynamics tokens against a textual CoT (meta-actions) and a dense visual
CoT (predicting the future frame as many visual tokens). Both stand-ins here reuse the policy's CoT
segment [BOD, c_1 .. c_L, EOD] and the ``Vocab`` machinery: a *layout* gives each of the L slots its
[low, high) id window inside a small id space, exactly as the Dynamics Tokenizer's ``token_range`` does.

* ``meta``: 2 tokens, the expert's speed intent x direction over the 4 s plan, read off the ground-truth
  trajectory (``meta_tokens``): speed in {stop, decelerate, keep, accelerate}, direction in {straight,
  turn left, turn right, lane change left, lane change right}. The textual CoT of meta-action VLAs.
* ``bev``: the future BEV_{t+1} as a G x G grid of class tokens (``bev_tokens``; G = 8 gives 64 tokens,
  four times the Dynamics CoT's 16): each cell holds its most frequent object class if objects cover
  at least ``OBJECT_SHARE`` of it (so small vehicles and pedestrians survive the pooling), else its
  most frequent road class. The dense visual CoT, at a resolution the CPU can train.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dynvla_jax.world import schema

SPEED_CLASSES: tuple[str, ...] = ("stop", "decelerate", "keep", "accelerate")
DIRECTION_CLASSES: tuple[str, ...] = ("straight", "turn_left", "turn_right", "lane_change_left",
                                      "lane_change_right")
STOP_SPEED = 0.5  # m/s: a plan ending below this is "stop"
SPEED_BAND = 0.15  # relative change of speed beyond which the intent is (de)celerate
TURN_HEADING = 0.35  # rad: final heading beyond which the plan turns
LANE_CHANGE_OFFSET = 1.5  # m: final lateral offset (without a turn) beyond which it changes lane
OBJECT_SHARE = 0.125  # share of a BEV cell that objects must cover to win the cell
OBJECT_CLASSES: tuple[int, ...] = (3, 4, 5)  # vehicle, pedestrian_cyclist, static_object (schema order)


@dataclasses.dataclass(frozen=True)
class MetaLayout:
  """Two slots: speed intent ids [0, 4), direction ids [4, 9)."""

  @property
  def vocab_size(self) -> int:
    return len(SPEED_CLASSES) + len(DIRECTION_CLASSES)

  @property
  def num_tokens(self) -> int:
    return 2

  def token_range(self) -> tuple[np.ndarray, np.ndarray]:
    s = len(SPEED_CLASSES)
    return np.array([0, s], np.int32), np.array([s, self.vocab_size], np.int32)


@dataclasses.dataclass(frozen=True)
class BevLayout:
  """G * G slots, each a BEV class id in [0, num_classes)."""

  grid: int = 8
  num_classes: int = len(schema.BEV_CLASSES)

  def __post_init__(self):
    if not isinstance(self.grid, int) or not 1 <= self.grid <= 32:
      raise ValueError(f"BevLayout.grid: expected an int in [1, 32], got {self.grid!r}")

  @property
  def vocab_size(self) -> int:
    return self.num_classes

  @property
  def num_tokens(self) -> int:
    return self.grid * self.grid

  def token_range(self) -> tuple[np.ndarray, np.ndarray]:
    n = self.num_tokens
    return np.zeros(n, np.int32), np.full(n, self.num_classes, np.int32)


def meta_tokens(trajectory: np.ndarray, ego_state: np.ndarray, dt: float = 0.5) -> np.ndarray:
  """int32 [N, 2] (speed id, direction id) of expert plans [N, 8, 3] from ego states [N, 5].

  Speed: the plan's final speed (last segment) against the current speed |v|; direction: the final
  heading, then the final lateral offset.
  """
  traj = np.asarray(trajectory, np.float64)
  ego = np.asarray(ego_state, np.float64)
  if traj.ndim != 3 or traj.shape[2] != 3 or ego.shape != (traj.shape[0], 5):
    raise ValueError(f"meta_tokens: expected trajectory [N, 8, 3] and ego_state [N, 5], got "
                     f"{list(traj.shape)} and {list(ego.shape)}")
  v0 = np.hypot(ego[:, 0], ego[:, 1])
  v_end = np.linalg.norm(traj[:, -1, :2] - traj[:, -2, :2], axis=-1) / dt
  speed = np.where(v_end < STOP_SPEED, 0,
                   np.where(v_end < v0 * (1 - SPEED_BAND), 1, np.where(v_end > v0 * (1 + SPEED_BAND) + 0.5, 3, 2)))
  heading, lateral = traj[:, -1, 2], traj[:, -1, 1]
  direction = np.where(heading > TURN_HEADING, 1, np.where(heading < -TURN_HEADING, 2,
                       np.where(lateral > LANE_CHANGE_OFFSET, 3, np.where(lateral < -LANE_CHANGE_OFFSET, 4, 0))))
  return np.stack([speed, direction + len(SPEED_CLASSES)], axis=1).astype(np.int32)


def bev_tokens(bev: np.ndarray, grid: int = 8, num_classes: int = len(schema.BEV_CLASSES)) -> np.ndarray:
  """int32 [N, grid * grid] class tokens of BEV class maps [N, Hb, Wb] (row-major cells)."""
  bev = np.asarray(bev)
  if bev.ndim != 3 or bev.shape[1] % grid or bev.shape[2] % grid:
    raise ValueError(f"bev_tokens: expected class maps [N, Hb, Wb] with Hb, Wb divisible by grid={grid}, "
                     f"got {list(bev.shape)}")
  n, h, w = bev.shape
  cells = bev.reshape(n, grid, h // grid, grid, w // grid).transpose(0, 1, 3, 2, 4).reshape(n, grid * grid, -1)
  counts = np.stack([(cells == c).sum(-1) for c in range(num_classes)], axis=-1)  # [N, G*G, C]
  obj = np.asarray(OBJECT_CLASSES)
  road = np.asarray([c for c in range(num_classes) if c not in OBJECT_CLASSES])
  obj_counts = counts[..., obj]
  use_obj = obj_counts.max(-1) >= OBJECT_SHARE * cells.shape[-1]
  out = np.where(use_obj, obj[np.argmax(obj_counts, -1)], road[np.argmax(counts[..., road], -1)])
  return out.astype(np.int32)
