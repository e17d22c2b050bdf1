"""ADE / FDE, collision within 3 s, red-light compliance, and ``baselines.evaluate`` on the hand-built
catalogue (the same batch shape as test_metrics_pdm, so the compiled scorer is reused)."""

from __future__ import annotations

import types

import jax
import numpy as np
import pytest

from dynvla_jax.metrics import baselines, driving, pdm, scenes, tracking
from dynvla_jax.world.config import FAMILIES

RED, GREEN = 3, 1


@pytest.fixture(scope="module")
def catalogue():
  cases = scenes.catalogue()
  names = list(cases)
  sc, plans, egos, refs = (scenes.stack([cases[n][i] for n in names]) for i in range(4))
  return names, sc, plans, egos, refs


def test_displacement_errors():
  gt = scenes.plan(10.0)
  shifted = gt.copy()
  shifted[:, 1] += 1.0
  shifted[-1, 0] += 3.0
  ade, fde = driving.displacement_errors(shifted, gt)
  np.testing.assert_allclose(float(fde), np.hypot(1.0, 3.0), rtol=1e-6)
  np.testing.assert_allclose(float(ade), (7 * 1.0 + np.hypot(1.0, 3.0)) / 8, rtol=1e-6)


def test_collision_within_3s_counts_any_overlap(catalogue):
  names, sc, plans, egos, refs = catalogue
  _, states = pdm.pdm_score(plans, egos, sc, refs, return_states=True)
  m = driving.driving_metrics(plans, states, refs, sc)
  col = dict(zip(names, np.asarray(m.collision_3s)))
  assert col["head_on"] == 1.0 and col["cone"] == 1.0
  assert col["rear_ended_stopped"] == 1.0  # not at fault, still a collision
  assert col["clean"] == 0.0 and col["near_miss"] == 0.0 and col["ttc_next_lane"] == 0.0
  ade = dict(zip(names, np.asarray(m.ade)))
  assert ade["clean"] == 0.0


def test_red_light_compliance():
  road = scenes.road_map(stop_line_x=20.0)
  route = scenes.lane_route(road)
  light = np.full(51, GREEN, np.int32)
  light[5:] = RED
  sc = scenes.stack([scenes.scene(road, route, light=light)] * 3
                    + [scenes.scene(road, route, light=GREEN)])
  plans = np.stack([scenes.plan(10.0), scenes.plan(3.0), scenes.plan(10.0), scenes.plan(10.0)])
  egos = np.stack([scenes.ego_state(v) for v in (10.0, 3.0, 10.0, 10.0)])
  # Case 2 runs the light but the light turns red only after the crossing (front bumper at x = 20 at
  # t ~ 1.6 s): make it red from 3 s on.
  light_late = np.full(51, GREEN, np.int32)
  light_late[30:] = RED
  sc = sc.replace(light=np.stack([light, light, light_late, np.full(51, GREEN, np.int32)]))
  states = tracking.simulate(plans, egos)
  comply, applicable = jax.jit(jax.vmap(driving.light_compliance))(states, sc)
  np.testing.assert_array_equal(np.asarray(comply), [0.0, 1.0, 1.0, 1.0])
  np.testing.assert_array_equal(np.asarray(applicable), [True, True, True, False])


def test_baselines():
  ego = np.stack([scenes.ego_state(10.0), scenes.ego_state(0.0)])
  cv = np.asarray(baselines.constant_velocity(ego))
  np.testing.assert_allclose(cv[0, :, 0], 10.0 * 0.5 * np.arange(1, 9), rtol=1e-6)
  assert np.all(cv[1] == 0.0) and np.all(cv[0, :, 1:] == 0.0)
  assert np.all(np.asarray(baselines.stand_still(ego)) == 0.0)
  brake = np.asarray(baselines.constant_brake(ego))
  np.testing.assert_allclose(brake[0, :, 0], [4.625, 8.5, 11.625, 14.0, 15.625, 16.5, 100 / 6, 100 / 6], rtol=1e-5)
  assert np.all(brake[1] == 0.0) and np.all(brake[0, :, 1:] == 0.0)
  expert = np.stack([scenes.plan(10.0)] * 2)
  noisy = np.asarray(baselines.noisy_expert(expert, jax.random.key(0)))
  assert noisy.shape == expert.shape and 0.2 < np.std(noisy - expert) < 0.6
  sample = types.SimpleNamespace(ego_state=ego, trajectory=expert)
  plans = baselines.baseline_plans(sample, jax.random.key(0))
  assert set(plans) == set(baselines.METHODS)
  # Slowed plans: half speed along the same path reaches at 4 s the pose the plan held at 2 s, and at
  # 0.5 s half way from the origin to its first pose; factor 1 is the plan itself.
  curve = np.stack([np.linspace(1, 8, 8) ** 1.5, 0.1 * np.linspace(1, 8, 8) ** 2, 0.02 * np.arange(1, 9)], -1)
  half = np.asarray(baselines.slowed(curve[None], 0.5))[0]
  np.testing.assert_allclose(half[1::2], curve[:4], rtol=1e-6)
  np.testing.assert_allclose(half[0], 0.5 * curve[0], rtol=1e-6)
  np.testing.assert_allclose(np.asarray(baselines.slowed(curve, 1.0)), curve, rtol=1e-6)
  with pytest.raises(ValueError, match=r"factor in \(0, 1\]"):
    baselines.slowed(curve, 0.0)


def test_evaluate_aggregates_per_family(catalogue):
  names, sc, plans, egos, refs = catalogue
  family = np.arange(len(names)) % 3
  sample = types.SimpleNamespace(ego_state=egos, trajectory=refs, scene=sc, family=family)
  out = baselines.evaluate(plans, sample, batch_size=len(names))
  result = pdm.pdm_score(plans, egos, sc, refs)
  pdms = np.asarray(result.pdms)
  assert out["count"] == len(names)
  assert out["overall"]["pdms"] == pytest.approx(float(pdms.mean()), abs=1e-6)
  assert out["overall"]["invalid"] == pytest.approx(2 / len(names))  # the nan and inf cases
  assert set(out["per_family"]) == set(FAMILIES[:3])
  for i, fam in enumerate(FAMILIES[:3]):
    assert out["per_family"][fam]["pdms"] == pytest.approx(float(pdms[family == i].mean()), abs=1e-6)
  assert all(np.isfinite(v) for v in out["overall"].values() if v == v)
  # A padded last chunk (20 samples in a chunk of 22) drops the padding.
  first = types.SimpleNamespace(ego_state=egos[:20], trajectory=refs[:20],
                                scene=jax.tree.map(lambda x: x[:20], sc), family=family[:20])
  padded = baselines.evaluate(plans[:20], first, batch_size=len(names))
  assert padded["count"] == 20
  assert padded["overall"]["pdms"] == pytest.approx(float(pdms[:20].mean()), abs=1e-6)
