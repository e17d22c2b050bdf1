"""The generated samples: schema, determinism, split disjointness, physical consistency.

Generation sharded over 8 host devices is checked against these one-device samples in
``tests/sharding/multi_device_checks.py`` (an 8-device child process).
"""

import jax
import numpy as np
import pytest

from dynvla_jax.world import boxes
from dynvla_jax.world import config as wconfig
from dynvla_jax.world import dataset
from dynvla_jax.world import roads
from dynvla_jax.world import schema
from dynvla_jax.world import text
from dynvla_jax.world.vehicle import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH


def test_schema_shapes_and_dtypes(tiny_batch, tiny_world_cfg):
  cfg, b = tiny_world_cfg, tiny_batch
  B, A, T = 16, cfg.max_agents, cfg.scene_steps
  expect = {
      "images": ((B, cfg.num_images, cfg.image_height, cfg.image_width, 3), np.uint8),
      "bev": ((B, cfg.num_bev, cfg.bev_height, cfg.bev_width), np.uint8),
      "ego_motion": ((B, cfg.num_images - 1, 3), np.float32),
      "ego_state": ((B, 5), np.float32),
      "command": ((B,), np.int32),
      "instruction": ((B, text.MAX_WORDS), np.int32),
      "trajectory": ((B, wconfig.TRAJ_LEN, 3), np.float32),
      "family": ((B,), np.int32),
  }
  for name, (shape, dtype) in expect.items():
    arr = getattr(b, name)
    assert arr.shape == shape and arr.dtype == dtype, name
  assert b.scene.agent_box.shape == (B, T, A, 5)
  assert b.scene.agent_valid.shape == (B, T, A) and b.scene.agent_valid.dtype == bool
  assert b.scene.route.shape == (B, cfg.route_points, 3)
  assert b.bev.max() < schema.NUM_BEV_CLASSES
  for leaf in jax.tree.leaves(b):
    if np.issubdtype(leaf.dtype, np.floating):
      assert np.isfinite(leaf).all()


def test_families_are_balanced_and_labelled(tiny_batch):
  np.testing.assert_array_equal(tiny_batch.family, np.arange(16) % len(wconfig.FAMILIES))
  words = [text.decode(i) for i in tiny_batch.instruction]
  fam = [wconfig.FAMILIES[f] for f in tiny_batch.family]
  for f, w, c in zip(fam, words, tiny_batch.command):
    if f == "turn_left":
      assert w.startswith("turn left") and c == 0
    if f == "turn_right":
      assert w.startswith("turn right") and c == 2


def test_same_seed_gives_byte_identical_arrays(tiny_world_cfg, tiny_batch):
  again = dataset.generate(tiny_world_cfg, "test", 0, 16)
  for a, b in zip(jax.tree.leaves(tiny_batch), jax.tree.leaves(again)):
    assert a.tobytes() == b.tobytes()
  # A sub-range is the same samples as in the whole range (generation is per scene).
  part = dataset.generate(tiny_world_cfg, "test", 4, 3)
  np.testing.assert_array_equal(part.images, tiny_batch.images[4:7])


def test_splits_are_disjoint(tiny_world_cfg):
  keys = {s: np.asarray(jax.random.key_data(dataset.scene_keys(tiny_world_cfg, s, 0, 3000)[0])
                        if hasattr(jax.random, "key_data") else dataset.scene_keys(tiny_world_cfg, s, 0, 3000)[0])
          for s in wconfig.SPLITS}
  seen = {}
  for split, k in keys.items():
    for row in map(bytes, k.astype(np.uint32)):
      assert row not in seen, (split, seen.get(row))
      seen[row] = split
  train = dataset.generate(tiny_world_cfg, "train", 0, 2)
  test = dataset.generate(tiny_world_cfg, "test", 0, 2)
  assert not np.array_equal(train.images, test.images)


def test_ego_motion_composes_into_the_trajectory(tiny_batch, tiny_world_cfg):
  """Chaining the per-frame ego motions from t must land on the trajectory poses at t + k s."""
  steps_per_pose = int(round(tiny_world_cfg.frame_dt / wconfig.TRAJ_DT))
  for i in range(16):
    x = y = h = 0.0
    for k in range(1, 4):
      dx, dy, dh = tiny_batch.ego_motion[i, k]  # frame t+k-1 -> t+k
      x, y = x + np.cos(h) * dx - np.sin(h) * dy, y + np.sin(h) * dx + np.cos(h) * dy
      h = h + dh
      pose = tiny_batch.trajectory[i, k * steps_per_pose - 1]
      np.testing.assert_allclose([x, y], pose[:2], atol=1e-3)
      np.testing.assert_allclose(np.arctan2(np.sin(h - pose[2]), np.cos(h - pose[2])), 0.0, atol=1e-4)


def test_expert_stays_on_the_road_and_clear_of_agents(tiny_batch):
  """The expert's plan keeps every box corner on the drivable area and hits no agent ahead of it."""
  b = tiny_batch
  # Jitted once for the 16 samples (op by op, every sample would rerun each kernel's dispatch).
  on_road = jax.jit(lambda road, ego: roads.drivable(road, boxes.corners(ego)))
  overlap = jax.jit(boxes.overlap)
  for i in range(16):
    sample = jax.tree.map(lambda x: x[i], b)
    traj = np.concatenate([np.zeros((1, 3), np.float32), sample.trajectory])
    ego = boxes.from_rear_axle(traj, EGO_LENGTH, EGO_WIDTH, EGO_REAR_AXLE_TO_CENTER)
    assert bool(np.all(on_road(sample.scene.road, ego))), wconfig.FAMILIES[i % 8]
    steps = np.arange(0, 41, 5)
    agents = sample.scene.agent_box[steps]
    hit = np.asarray(overlap(ego[:, None], agents)) & sample.scene.agent_valid[steps]
    # NAVSIM's rule: an object more than 150 degrees off the ego's heading is behind (not at fault).
    rel = agents[..., :2] - traj[:, None, :2]
    angle = np.abs(np.angle(np.exp(1j * (np.arctan2(rel[..., 1], rel[..., 0]) - traj[:, None, 2]))))
    assert not (hit & (angle < np.deg2rad(150))).any(), wconfig.FAMILIES[i % 8]


def test_behaviour_per_family(tiny_batch):
  """Key behaviours show up in the right families: turns turn, give_way and emergency_brake slow down."""
  fam = np.asarray(tiny_batch.family)
  heading = tiny_batch.trajectory[:, -1, 2]
  left = fam == wconfig.FAMILIES.index("turn_left")
  right = fam == wconfig.FAMILIES.index("turn_right")
  # Turns turn the right way (some may still be waiting to give way at 4 s).
  assert (heading[left] > 0).all() and (heading[right] < 0).all()
  assert heading[left].max() > 0.5 and heading[right].min() < -0.5
  brake = fam == wconfig.FAMILIES.index("emergency_brake")
  v0 = tiny_batch.ego_state[brake, 0]
  v_end = np.linalg.norm(tiny_batch.trajectory[brake, -1, :2] - tiny_batch.trajectory[brake, -2, :2], axis=-1) / 0.5
  assert (v_end < v0).all()
  # The leader of emergency_brake scenes brakes (brake lights on at some point in the clip).
  assert tiny_batch.scene.agent_brake[brake, :, 0].any(axis=1).all()


@pytest.mark.parametrize("split,start,size", [("test", 30, 4), ("val", -1, 2), ("nope", 0, 1)])
def test_bad_ranges_raise(tiny_world_cfg, split, start, size):
  with pytest.raises(ValueError):
    dataset.generate(tiny_world_cfg, split, start, size)
