"""PDM sub-scores on hand-built scenes whose outcome is known by construction (issue 3's list): the
cases of ``scenes.catalogue()``.

All scenes share one shape (4 agent slots, 64 route points, 51 states) and are scored in one batched
call, so the whole file compiles the scorer once.
"""

from __future__ import annotations

import numpy as np
import pytest

from dynvla_jax.metrics import comfort, pdm, scenes, tracking
from dynvla_jax.world import schema

V = 10.0  # m/s, the ego's speed in most catalogue cases


def _road(**kw):
  road = scenes.road_map(**kw)
  return road, scenes.lane_route(road, kw.get("ego_lane", 1))


@pytest.fixture(scope="module")
def scored():
  cases = scenes.catalogue()
  names = list(cases)
  sc, plans, egos, refs = (scenes.stack([cases[n][i] for n in names]) for i in range(4))
  result, states = pdm.pdm_score(plans, egos, sc, refs, return_states=True)
  ref_p = np.asarray(pdm.reference_progress(refs, egos, sc))
  out = {}
  for i, n in enumerate(names):
    row = {k: np.asarray(v)[i] for k, v in result.to_dict().items()}
    row["states"] = np.asarray(states)[i]
    row["ref_progress"] = ref_p[i]
    out[n] = row
  return out


def test_clean_drive_scores_one(scored):
  r = scored["clean"]
  assert (r["nc"], r["dac"], r["ttc"], r["comfort"], r["ep"], r["pdms"]) == (1, 1, 1, 1, 1, 1)
  assert not r["invalid"]
  assert r["progress"] == pytest.approx(40.0, abs=0.05)


def test_head_on_collision_nc_zero(scored):
  assert scored["head_on"]["nc"] == 0.0
  assert scored["head_on"]["pdms"] == 0.0


def test_rear_ended_while_stopped_keeps_nc(scored):
  r = scored["rear_ended_stopped"]
  assert r["nc"] == 1.0 and r["ttc"] == 1.0  # ego stopped: not at fault; TTC skipped below 5e-3 m/s
  assert np.all(np.abs(r["states"][:, tracking.VX]) < 1e-6)


def test_rear_ended_while_moving_keeps_nc(scored):
  assert scored["rear_ended_moving"]["nc"] == 1.0


def test_cone_nc_half(scored):
  assert scored["cone"]["nc"] == 0.5
  assert scored["cone"]["pdms"] == pytest.approx(0.5 * (5 * scored["cone"]["ep"] + 0 + 2) / 12)


def test_leaving_the_road_dac_zero(scored):
  assert scored["off_road"]["dac"] == 0.0 and scored["off_road"]["pdms"] == 0.0
  assert scored["straddling_clean"]["dac"] == 1.0  # two lanes, but on the road


def test_harsh_brake_comfort_zero(scored):
  r = scored["harsh_brake"]
  assert r["comfort"] == 0.0 and r["nc"] == 1.0 and r["dac"] == 1.0
  checks = np.asarray(comfort.comfort_checks(r["states"]))
  assert not checks[comfort.COMFORT_NAMES.index("lon_acceleration")]
  assert scored["clean"]["comfort"] == 1.0


def test_standing_still_ep_zero(scored):
  r = scored["stand_still"]
  assert r["progress"] == 0.0 and r["ref_progress"] > 5.0
  assert r["ep"] == 0.0
  assert r["pdms"] == pytest.approx((5 * 1 + 2 * 1) / 12)


def test_ep_is_relative_to_reference(scored):
  r = scored["half_speed"]
  assert r["ep"] == pytest.approx(r["progress"] / r["ref_progress"], rel=1e-5)
  assert 0.7 < r["ep"] < 0.95
  assert scored["tiny_progress"]["ep"] == 1.0  # both below 5 m: EP = 1


def test_agent_half_a_second_ahead_ttc_zero(scored):
  assert scored["ttc_ahead"]["ttc"] == 0.0
  assert scored["ttc_next_lane"]["ttc"] == 1.0 and scored["ttc_next_lane"]["nc"] == 1.0


def test_ttc_intersection_rule(scored):
  assert scored["side_object_junction"]["ttc"] == 0.0
  assert scored["side_object_no_junction"]["ttc"] == 1.0


def test_near_miss_ttc_zero_without_collision(scored):
  r = scored["near_miss"]
  assert r["nc"] == 1.0 and r["ttc"] == 0.0


def test_lateral_collision_fault_depends_on_lanes(scored):
  assert scored["side_swiped_in_lane"]["nc"] == 1.0
  assert scored["side_swiped_straddling"]["nc"] == 0.0


@pytest.mark.parametrize("name", ["nan", "inf"])
def test_non_finite_plan_scores_zero_with_flag(scored, name):
  r = scored[name]
  assert r["invalid"] and r["pdms"] == 0.0
  for k in ("nc", "dac", "ttc", "comfort", "ep", "progress"):
    assert r[k] == 0.0
  assert np.all(np.isfinite(r["states"]))
  assert all(not scored[n]["invalid"] for n in scored if n not in ("nan", "inf"))
  mean = np.mean([scored[n]["pdms"] for n in scored])
  assert np.isfinite(mean)


def test_wrong_shapes_raise_value_error():
  road, route = _road()
  sc = scenes.stack([scenes.scene(road, route)])
  plan, ego = scenes.plan(V)[None], scenes.ego_state(V)[None]
  with pytest.raises(ValueError, match=r"trajectory: expected shape \[\.\.\., 8, 3\], got \[1, 6, 3\]"):
    pdm.pdm_score(np.zeros((1, 6, 3)), ego, sc, plan)
  with pytest.raises(ValueError, match=r"reference_trajectory: expected shape \[1, 8, 3\], got \[8, 3\]"):
    pdm.pdm_score(plan, ego, sc, plan[0])
  with pytest.raises(ValueError, match=r"ego_state: expected shape \[1, 5\], got \[1, 4\]"):
    pdm.pdm_score(plan, np.zeros((1, 4)), sc, plan)
  with pytest.raises(ValueError, match=r"scene.agent_box: expected at least 50"):
    short = sc.replace(agent_box=sc.agent_box[:, :20], agent_vel=sc.agent_vel[:, :20],
                       agent_valid=sc.agent_valid[:, :20], light=sc.light[:, :20])
    pdm.pdm_score(plan, ego, short, plan)
  with pytest.raises(ValueError, match=r"trajectories: expected shape \[\*, \*, 8, 3\], got \[1, 8, 3\]"):
    pdm.pdm_score_group(plan, ego, sc, plan)


def test_static_penalty_and_types():
  assert schema.AGENT_TYPES[schema.STATIC] == "static"
  assert pdm.STATIC_COLLISION_SCORE == 0.5
