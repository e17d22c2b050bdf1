"""The vectorized scorer against a loop-by-loop numpy port of NAVSIM v1's PDMScorer on random scenes.

The port follows ``pdm_scorer.py`` literally -- per-state / per-object loops with ignore lists, angles by
arctan2 as nuPlan's ``is_agent_ahead`` / ``is_agent_behind``, lane and drivable membership by
point-in-polygon on ``roads.polygons`` (matplotlib.path), comfort with ``scipy.signal.savgol_filter`` --
and scores the same simulated states, so it checks the closed forms and the first-event encoding of
``pdm.py``. Random scenes use the catalogue's shapes (4 agent slots, 64 route points, 22 scenes), so the
compiled scorer of the other tests is reused.
"""

from __future__ import annotations

import jax
from matplotlib.path import Path
import numpy as np
from scipy.signal import savgol_filter

from dynvla_jax.metrics import geometry, pdm, scenes
from dynvla_jax.world import roads, schema

N = 22


def _corners(box):
  c, s = np.cos(box[..., 2]), np.sin(box[..., 2])
  hl, hw = box[..., 3] / 2, box[..., 4] / 2
  lon = np.stack([hl, -hl, -hl, hl], -1)
  lat = np.stack([hw, hw, -hw, -hw], -1)
  return np.stack([box[..., 0, None] + c[..., None] * lon - s[..., None] * lat,
                   box[..., 1, None] + s[..., None] * lon + c[..., None] * lat], -1)


def _intersects(p, q):
  for poly in (p, q):
    for e in np.roll(poly, -1, axis=0) - poly:
      n = np.array([-e[1], e[0]])
      if (p @ n).max() < (q @ n).min() or (q @ n).max() < (p @ n).min():
        return False
  return True


def _segment_hits(a, b, poly):
  seg = np.stack([a, b])
  for n in [np.array([-(b - a)[1], (b - a)[0]])] + [np.array([-e[1], e[0]]) for e in np.roll(poly, -1, 0) - poly]:
    if (seg @ n).max() < (poly @ n).min() or (poly @ n).max() < (seg @ n).min():
      return False
  return True


def _angle(pose, point):
  bearing = np.arctan2(point[1] - pose[1], point[0] - pose[0])
  return abs(np.arctan2(np.sin(pose[2] - bearing), np.cos(pose[2] - bearing)))


def _project(point, line):
  seg = np.diff(line, axis=0)
  cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
  t = np.clip(((point - line[:-1]) * seg).sum(1) / (seg * seg).sum(1), 0, 1)
  k = np.argmin(np.linalg.norm(line[:-1] + t[:, None] * seg - point, axis=1))
  return cum[k] + t[k] * np.linalg.norm(seg[k])


def _ego(states):
  c, s = np.cos(states[:, 2]), np.sin(states[:, 2])
  centre = states[:, :2] + geometry.EGO_REAR_AXLE_TO_CENTER * np.stack([c, s], -1)
  box = np.concatenate([centre, states[:, 2:3], np.full((len(states), 1), geometry.EGO_LENGTH),
                        np.full((len(states), 1), geometry.EGO_WIDTH)], -1)
  return box, _corners(box)


def _areas(states, road):
  polys = roads.polygons(road)
  drivable = [Path(p) for p in polys["drivable"]]
  junction = None if polys["junction"] is None else Path(polys["junction"])
  lanes = [Path(p) for _, p in polys["lanes"]]
  _, corners = _ego(states)
  multi, nondrv, in_junction = [], [], []
  for i in range(len(states)):
    pts = corners[i]
    in_j = junction.contains_points(pts) if junction is not None else np.zeros(4, bool)
    # The junction stands in for nuPlan's lane connectors: inside it a corner is in that one "lane".
    member = [lane.contains_points(pts) & ~in_j for lane in lanes] + [in_j]
    counts = np.array([m.sum() for m in member])
    multi.append((counts > 0).sum() > 1 and not np.any(counts == 4))
    nondrv.append(not np.all(np.any([d.contains_points(pts) for d in drivable], axis=0)))
    in_junction.append(junction is not None and junction.contains_point(states[i, :2]))
  return np.array(multi), np.array(nondrv), np.array(in_junction)


def _navsim_score(states, sc, ref_progress):
  """(nc, dac, ttc, comfort, raw progress) of one simulated trajectory, NAVSIM's loops."""
  multi, nondrv, in_junction = _areas(states, sc.road)
  ego_box, ego_corners = _ego(states)
  agent_corners = _corners(sc.agent_box)
  n, a_slots = len(states), sc.agent_box.shape[1]
  speed = np.hypot(states[:, 3], states[:, 4])
  first = {a: int(np.argmax(sc.agent_valid[:, a])) for a in range(a_slots)}
  stopped = {a: sc.agent_type[a] == schema.STATIC or np.hypot(*sc.agent_vel[first[a], a]) <= 0.05
             for a in range(a_slots)}
  nc, ignored = 1.0, set()
  for i in range(n):
    for a in range(a_slots):
      if not sc.agent_valid[i, a] or a in ignored or not _intersects(ego_corners[i], agent_corners[i, a]):
        continue
      if speed[i] <= 0.05:
        kind = "stopped_ego"
      elif stopped[a]:
        kind = "stopped_track"
      elif _angle(states[i, :3], sc.agent_box[i, a, :2]) > np.deg2rad(150):
        kind = "rear"
      elif _segment_hits(ego_corners[i, 0], ego_corners[i, 3], agent_corners[i, a]):
        kind = "front"
      else:
        kind = "lateral"
      if kind in ("front", "stopped_track") or ((multi[i] or nondrv[i]) and kind == "lateral"):
        nc = min(nc, 0.5 if sc.agent_type[a] == schema.STATIC else 0.0)
      else:
        ignored.add(a)
  dac = 0.0 if nondrv.any() else 1.0
  ttc, ignored = 1.0, set()
  for i in range(n):
    for step in (0, 3, 6, 9):
      j = i + step
      shift = speed[i] * step * 0.1 * np.array([np.cos(states[i, 2]), np.sin(states[i, 2])])
      for a in range(a_slots):
        if not sc.agent_valid[j, a] or a in ignored or speed[i] < 5e-3:
          continue
        if not _intersects(ego_corners[i] + shift, agent_corners[j, a]):
          continue
        angle = _angle(states[i, :3], sc.agent_box[j, a, :2])
        if angle < np.deg2rad(30) or ((multi[i] or nondrv[i] or in_junction[i]) and angle <= np.deg2rad(150)):
          ttc = 0.0
        else:
          ignored.add(a)
  ax, ay, heading = states[:, 5], states[:, 6], np.unwrap(states[:, 2])
  lon = savgol_filter(ax, 41, 2)
  lat = savgol_filter(ay, 41, 2)
  jerk = savgol_filter(savgol_filter(np.hypot(ax, ay), 8, 2), 41, 2, deriv=1, delta=0.1)
  lon_jerk = savgol_filter(savgol_filter(ax, 8, 2), 41, 2, deriv=1, delta=0.1)
  yaw_rate = savgol_filter(heading, 5, 2, deriv=1, delta=0.1)
  yaw_acc = savgol_filter(heading, 5, 3, deriv=2, delta=0.1)
  comfort = float(np.all((lon > -4.05) & (lon < 2.40)) and np.all(np.abs(lat) < 4.89)
                  and np.all(np.abs(jerk) < 8.37) and np.all(np.abs(lon_jerk) < 4.13)
                  and np.all(np.abs(yaw_rate) < 0.95) and np.all(np.abs(yaw_acc) < 1.93))
  route = sc.route[:, :2]
  raw = max(_project(ego_box[-1, :2], route) - _project(ego_box[0, :2], route), 0.0)
  return nc, dac, ttc, comfort, raw


def test_vectorized_scorer_matches_navsim_loops():
  rng = np.random.default_rng(7)
  sc, expert, ego = scenes.random_scenes(rng, N, max_agents=4, route_points=64)
  # Half the scenes get a junction around the ego's path (TTC's intersection rule).
  has_j = np.arange(N) % 2 == 1
  junction = np.where(has_j[:, None], np.array([25.0, 0.0, 0.0, 12.0, 10.0], np.float32), sc.road.junction)
  sc = sc.replace(road=sc.road.replace(junction=junction.astype(np.float32), has_junction=has_j))
  noise = rng.normal(size=expert.shape) * np.array([0.8, 0.8, 0.06]) * (np.arange(N) % 3)[:, None, None]
  plans = (expert + noise).astype(np.float32)
  result, states = pdm.pdm_score(plans, ego, sc, expert, return_states=True)
  ref_p = np.asarray(pdm.reference_progress(expert, ego, sc))
  states = np.asarray(states, np.float64)
  got = {k: np.asarray(v) for k, v in result.to_dict().items()}
  sc_np = jax.tree.map(np.asarray, sc)
  events = {"nc": set(), "ttc": set(), "comfort": set(), "dac": set()}
  for b in range(N):
    one = jax.tree.map(lambda x: x[b], sc_np)
    nc, dac, ttc, comfort, raw = _navsim_score(states[b], one, ref_p[b])
    assert (got["nc"][b], got["dac"][b], got["ttc"][b], got["comfort"][b]) == (nc, dac, ttc, comfort), b
    np.testing.assert_allclose(got["progress"][b], raw, atol=2e-3)
    m = nc * dac
    p = raw * m
    best = max(p, ref_p[b])
    ep = p / best if best > 5.0 else (0.0 if m == 0 else 1.0)
    np.testing.assert_allclose(got["ep"][b], ep, atol=1e-3)
    np.testing.assert_allclose(got["pdms"][b], m * (5 * ep + 5 * ttc + 2 * comfort) / 12, atol=1e-3)
    for k, v in (("nc", nc), ("ttc", ttc), ("comfort", comfort), ("dac", dac)):
      events[k].add(v)
  # The random scenes exercise both outcomes of every sub-score.
  assert events["nc"] >= {0.0, 1.0} and events["ttc"] == {0.0, 1.0} and events["comfort"] == {0.0, 1.0}
