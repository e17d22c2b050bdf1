"""Bench2Drive route-score arithmetic on hand-built episodes (exact expected scores)."""

import math

import numpy as np
import pytest

from dynvla_jax.metrics import bench2drive as b2d


def test_penalties_are_the_leaderboards():
  assert b2d.PENALTIES["collision_pedestrian"] == 0.5
  assert b2d.PENALTIES["collision_vehicle"] == 0.6
  assert b2d.PENALTIES["collision_static"] == 0.65
  assert b2d.PENALTIES["red_light"] == 0.7
  assert b2d.PENALTIES["timeout"] == 0.7
  assert set(b2d.INFRACTIONS) == set(b2d.PENALTIES)


@pytest.mark.parametrize("completion, counts, outside, expected", [
    (1.0, {}, 0.0, 100.0),  # clean run
    (0.5, {}, 0.0, 50.0),  # half the route, nothing else
    (1.0, {"collision_pedestrian": 1}, 0.0, 50.0),
    (1.0, {"collision_vehicle": 2}, 0.0, 36.0),  # every occurrence multiplies: 0.6 ** 2
    (0.8, {"collision_pedestrian": 1, "collision_vehicle": 2}, 0.0, 80 * 0.5 * 0.36),  # 14.4
    (1.0, {"collision_static": 1, "red_light": 1}, 0.0, 100 * 0.65 * 0.7),  # 45.5
    (0.9, {"timeout": 1}, 0.0, 63.0),
    (1.0, {"off_road": 1}, 0.0, 65.0),  # a layout collision
    (1.0, {}, 0.25, 75.0),  # a quarter of the distance outside the route lanes
    (0.6, {"red_light": 2, "timeout": 1}, 0.5, 60 * 0.49 * 0.7 * 0.5),  # 10.29
    (0.0, {"collision_vehicle": 3}, 0.0, 0.0),
])
def test_route_score_hand_built(completion, counts, outside, expected):
  assert math.isclose(b2d.route_score(completion, counts, outside), expected, rel_tol=1e-12, abs_tol=1e-12)


def test_counts_as_sequence_in_infraction_order():
  counts = np.zeros(len(b2d.INFRACTIONS), int)
  counts[b2d.INFRACTIONS.index("collision_vehicle")] = 1
  counts[b2d.INFRACTIONS.index("red_light")] = 1
  assert math.isclose(b2d.route_score(1.0, counts), 100 * 0.6 * 0.7)
  with pytest.raises(ValueError, match="counts"):
    b2d.penalty_factor([1, 2])


def test_success_needs_full_completion_and_no_infraction():
  assert b2d.route_success(1.0, {})
  assert not b2d.route_success(0.99, {})
  assert not b2d.route_success(1.0, {"red_light": 1})
  assert not b2d.route_success(1.0, {}, outside_share=0.01)


@pytest.mark.parametrize("kwargs, match", [
    ({"completion": 1.2, "counts": {}}, "completion"),
    ({"completion": 0.5, "counts": {"speeding": 1}}, "unknown infraction"),
    ({"completion": 0.5, "counts": {"red_light": -1}}, "red_light"),
    ({"completion": 0.5, "counts": {}, "outside_share": 2.0}, "outside_share"),
])
def test_bad_input_raises(kwargs, match):
  with pytest.raises(ValueError, match=match):
    b2d.route_score(**kwargs)


def test_summarize_driving_score_success_rate_and_abilities():
  z = [0] * len(b2d.INFRACTIONS)
  veh = list(z)
  veh[b2d.INFRACTIONS.index("collision_vehicle")] = 1
  families = ["lane_follow", "overtaking", "overtaking", "turn_left", "turn_right", "give_way"]
  completion = [1.0, 1.0, 0.5, 1.0, 1.0, 1.0]
  counts = [z, z, z, veh, z, z]
  out = b2d.summarize(completion, counts, [0.0] * 6, families)
  scores = [100, 100, 50, 60, 100, 100]
  assert math.isclose(out["driving_score"], np.mean(scores))
  assert math.isclose(out["success_rate"], 100 * 4 / 6)
  assert out["abilities"] == {"Merging": 50.0, "Overtaking": 50.0, "Give Way": 100.0}  # absent ones left out
  assert math.isclose(out["mean_ability"], (50 + 50 + 100) / 3)
  assert out["per_family"]["overtaking"] == {"driving_score": 75.0, "success_rate": 50.0, "completion": 75.0,
                                             "routes": 2}
  assert math.isclose(out["infractions"]["collision_vehicle"], 1 / 6)
  assert out["routes"] == 6 and out["successes"] == [True, True, False, False, True, True]
  table = b2d.table_markdown({"A": out})
  assert "| A " in table and "Merging" in table and "Emergency Brake" not in table
  with pytest.raises(ValueError, match="summarize"):
    b2d.summarize(completion, counts[:2], [0.0] * 6, families)
