"""Hand-built scenes and plans for checking the PDM Score (tests, the throughput benchmark, examples).

The PDM Score that DynVLA (seeds/000_4e724676378177d8.txt) reports is defined on NAVSIM scenes; its
sub-scores are checked here on small scenes whose outcome is known by construction: a multi-lane road
(straight or of constant curvature) laid out so the ego rear axle is at (0, 0) heading 0 in the centre
of one forward lane, agents moving with constant acceleration and yaw rate, and plans from constant
controls. Everything is plain numpy (float32) in the ``schema.Scene`` layout; ``stack`` batches scenes.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import numpy as np

from dynvla_jax.metrics import geometry, tracking
from dynvla_jax.world import roads, schema
from dynvla_jax.world.config import SIM_DT, TRAJ_DT, TRAJ_LEN

SCENE_STEPS = 51  # t .. t + 5 s at 0.1 s


@dataclasses.dataclass(frozen=True)
class Agent:
  """One logged agent: box and velocity over the scene's states, which states hold it, its type."""

  box: np.ndarray  # [T, 5]
  vel: np.ndarray  # [T, 2]
  valid: np.ndarray  # [T] bool
  kind: int = schema.VEHICLE


def road_map(*, lanes_fwd: int = 3, lanes_back: int = 1, ego_lane: int = 1, lane_width: float = 3.5,
             behind: float = 60.0, length: float = 300.0, curvature: float = 0.0,
             junction: Sequence[float] | None = None, stop_line_x: float | None = None,
             ego_offset: float = 0.0) -> roads.RoadMap:
  """A one-road map placed so the centre of forward lane ``ego_lane`` passes (0, ``-ego_offset``) with
  heading 0, i.e. the ego rear axle at (0, 0) sits ``ego_offset`` m left of that lane's centre.

  ``behind`` m of road lie behind the ego. ``junction`` is an optional oriented rectangle (cx, cy,
  heading, half_length, half_width) in the ego frame; ``stop_line_x`` an optional stop line across all
  forward lanes at arc length ``behind + stop_line_x`` (x = stop_line_x on a straight road).
  """
  d_ego = -(ego_lane + 0.5) * lane_width + ego_offset
  start = np.array([0.0, 0.0, 0.0], np.float32)
  ego = np.asarray(roads.frenet_to_xy(start, np.float32(curvature), np.float32(behind), np.float32(d_ego)))
  f32 = lambda *x: np.asarray(x, np.float32)
  stop = np.zeros((2, 2), np.float32)
  if stop_line_x is not None:
    s = np.float32(behind + stop_line_x)
    edge = lambda d: np.asarray(roads.frenet_to_xy(start, np.float32(curvature), s, np.float32(d)))[:2]
    a, b = edge(-lanes_fwd * lane_width), edge(0.0)
    stop = np.stack([a, b]).astype(np.float32)
  road = roads.RoadMap(
      pose=np.stack([start, np.zeros(3, np.float32)]),
      curvature=f32(curvature, 0.0), length=f32(length, 1.0),
      lanes_fwd=np.array([lanes_fwd, 1], np.int32), lanes_back=np.array([lanes_back, 0], np.int32),
      lane_width=f32(lane_width, lane_width), valid=np.array([True, False]),
      junction=np.zeros(5, np.float32), has_junction=np.array(False),
      stop_line=stop, has_stop_line=np.array(stop_line_x is not None),
      crosswalk=np.zeros(5, np.float32), has_crosswalk=np.array(False),
      parking=np.zeros(5, np.float32), has_parking=np.array(False))
  road = jax.tree.map(np.asarray, roads.transform(road, ego))
  if junction is not None:
    road = road.replace(junction=np.asarray(junction, np.float32), has_junction=np.array(True))
  return road


def lane_route(road: roads.RoadMap, lane: int = 1, num_points: int = 64, start: float = -20.0,
               end: float = 200.0) -> np.ndarray:
  """Centreline [P, 3] of forward lane ``lane`` of road 0 between arc lengths ``start`` and ``end``
  measured from the ego's station."""
  s_ego, _ = roads.frenet(road.pose[0], road.curvature[0], np.zeros(2, np.float32))
  s = np.linspace(start, end, num_points).astype(np.float32) + np.float32(s_ego)
  d = np.full_like(s, -(lane + 0.5) * float(road.lane_width[0]))
  return np.asarray(roads.frenet_to_xy(road.pose[0], road.curvature[0], s, d), np.float32)


def agent(x: float, y: float, heading: float = 0.0, *, speed: float = 0.0, accel: float = 0.0,
          yaw_rate: float = 0.0, length: float = 4.5, width: float = 1.9, kind: int = schema.VEHICLE,
          steps: int = SCENE_STEPS, valid_from: int = 0, valid_to: int | None = None) -> Agent:
  """An agent starting at box centre (x, y, heading), constant acceleration (speed clipped at 0) and
  yaw rate, integrated finely and sampled every 0.1 s."""
  sub = 10
  dt = SIM_DT / sub
  n = (steps - 1) * sub + 1
  v = np.maximum(speed + accel * dt * np.arange(n), 0.0)
  h = heading + yaw_rate * dt * np.arange(n)
  px = x + np.concatenate([[0.0], np.cumsum(v[:-1] * np.cos(h[:-1]) * dt)])
  py = y + np.concatenate([[0.0], np.cumsum(v[:-1] * np.sin(h[:-1]) * dt)])
  idx = np.arange(steps) * sub
  box = np.stack([px[idx], py[idx], h[idx], np.full(steps, length), np.full(steps, width)], -1)
  vel = np.stack([v[idx] * np.cos(h[idx]), v[idx] * np.sin(h[idx])], -1)
  valid = np.zeros(steps, bool)
  valid[valid_from:valid_to] = True
  return Agent(box.astype(np.float32), vel.astype(np.float32), valid, kind)


def cone(x: float, y: float, size: float = 0.5, steps: int = SCENE_STEPS) -> Agent:
  """A static object (traffic cone) of ``size`` x ``size`` m."""
  return agent(x, y, length=size, width=size, kind=schema.STATIC, steps=steps)


def scene(road: roads.RoadMap, route: np.ndarray, agents: Sequence[Agent] = (), *, max_agents: int = 4,
          light: np.ndarray | int = 0, speed_limit: float = 15.0, steps: int = SCENE_STEPS) -> schema.Scene:
  """A ``Scene`` with ``agents`` in the first slots and invalid padding up to ``max_agents``."""
  if len(agents) > max_agents:
    raise ValueError(f"scene: expected at most max_agents={max_agents} agents, got {len(agents)}")
  box = np.zeros((steps, max_agents, 5), np.float32)
  box[..., 3:] = 1.0
  vel = np.zeros((steps, max_agents, 2), np.float32)
  valid = np.zeros((steps, max_agents), bool)
  kind = np.zeros(max_agents, np.int32)
  for i, a in enumerate(agents):
    box[:, i], vel[:, i], valid[:, i], kind[i] = a.box, a.vel, a.valid, a.kind
  light = np.broadcast_to(np.asarray(light, np.int32), (steps,)).copy()
  return schema.Scene(agent_box=box, agent_vel=vel, agent_valid=valid, agent_type=kind,
                      agent_brake=np.zeros((steps, max_agents), bool),
                      agent_signal=np.zeros((steps, max_agents), np.int32), road=road,
                      route=np.asarray(route, np.float32), light=light,
                      ego_speed_limit=np.asarray(speed_limit, np.float32))


def stack(items):
  """Stack pytrees (scenes, arrays) along a new leading batch axis."""
  return jax.tree.map(lambda *x: np.stack([np.asarray(v) for v in x]), *items)


def plan(speed: float, *, accel: float = 0.0, yaw_rate: float = 0.0, lateral_speed: float = 0.0,
         min_speed: float = 0.0) -> np.ndarray:
  """A plan [8, 3] from constant controls: speed(t) = max(speed + accel t, min_speed) along a heading
  turning at ``yaw_rate``, plus a constant ``lateral_speed`` drift (m/s along the initial y axis,
  heading unchanged) to leave a lane or the road."""
  sub = 50
  dt = TRAJ_DT / sub
  n = TRAJ_LEN * sub + 1
  t = dt * np.arange(n)
  v = np.maximum(speed + accel * t, min_speed)
  h = yaw_rate * t
  x = np.concatenate([[0.0], np.cumsum(v[:-1] * np.cos(h[:-1]) * dt)])
  y = np.concatenate([[0.0], np.cumsum(v[:-1] * np.sin(h[:-1]) * dt)]) + lateral_speed * t
  idx = np.arange(1, TRAJ_LEN + 1) * sub
  return np.stack([x[idx], y[idx], h[idx]], -1).astype(np.float32)


def ego_state(speed: float, *, accel: float = 0.0, yaw_rate: float = 0.0) -> np.ndarray:
  """``Sample.ego_state`` [5] = (vx, vy, ax, ay, yaw_rate) of an ego driving straight at ``speed``."""
  return np.array([speed, 0.0, accel, speed * yaw_rate, yaw_rate], np.float32)


def random_scenes(rng: np.random.Generator, num: int, *, max_agents: int = 12, route_points: int = 128
                  ) -> tuple[schema.Scene, np.ndarray, np.ndarray]:
  """``num`` random scenes (curved multi-lane roads, traffic in all lanes, some cones) with expert-like
  plans and ego states, for throughput measurements: (Scene [num], plans [num, 8, 3], ego [num, 5])."""
  out, plans, egos = [], [], []
  for _ in range(num):
    lanes = int(rng.integers(2, 4))
    ego_lane = int(rng.integers(0, lanes))
    curvature = float(rng.uniform(-0.01, 0.01))
    road = road_map(lanes_fwd=lanes, lanes_back=int(rng.integers(1, 3)), ego_lane=ego_lane,
                    curvature=curvature, length=400.0, behind=80.0)
    route = lane_route(road, ego_lane, route_points, -20.0, 150.0)
    speed = float(rng.uniform(3.0, 15.0))
    agents = []
    for _ in range(max_agents):
      if rng.uniform() < 0.15:
        agents.append(cone(float(rng.uniform(10, 80)), float(rng.uniform(-8, 8))))
        continue
      lane = int(rng.integers(0, lanes))
      gap = float(rng.uniform(-40, 80))
      y = (ego_lane - lane) * 3.5 + float(rng.normal(0, 0.2))
      agents.append(agent(gap, y, float(curvature * gap), speed=float(rng.uniform(0, 15)),
                          yaw_rate=float(curvature * speed)))
    out.append(scene(road, route, agents, max_agents=max_agents))
    plans.append(plan(speed, accel=float(rng.uniform(-1, 1)), yaw_rate=curvature * speed))
    egos.append(ego_state(speed, yaw_rate=curvature * speed))
  return stack(out), np.stack(plans), np.stack(egos)


_V = 10.0  # m/s, the ego's speed in most catalogue cases
_LANE = 3.5  # m


def _road_and_route(**kw):
  road = road_map(**kw)
  return road, lane_route(road, kw.get("ego_lane", 1))


def catalogue() -> dict[str, tuple[schema.Scene, np.ndarray, np.ndarray, np.ndarray]]:
  """Hand-built cases with known PDM outcomes: name -> (scene, plan [8, 3], ego_state [5], reference plan
  [8, 3]). All share one shape (4 agent slots, 64 route points, 51 states), so they batch with ``stack``.
  The road is straight, 3 forward lanes + 1 oncoming, 3.5 m wide, the ego in the middle forward lane.
  """
  road, route = _road_and_route()
  cruise, ego = plan(_V), ego_state(_V)
  rest = ego_state(0.0)
  still = np.zeros((8, 3), np.float32)
  c = {}
  c["clean"] = (scene(road, route, [agent(30.0, _LANE, speed=_V)]), cruise, ego, cruise)
  c["head_on"] = (scene(road, route, [agent(45.0, 0.0, np.pi, speed=_V)]), cruise, ego, cruise)
  c["rear_ended_stopped"] = (scene(road, route, [agent(-15.0, 0.0, speed=_V)]), still, rest, still)
  c["cone"] = (scene(road, route, [cone(20.0, 0.0)]), cruise, ego, cruise)
  c["off_road"] = (scene(road, route), plan(_V, lateral_speed=-3.0), ego, cruise)
  c["harsh_brake"] = (scene(road, route), plan(15.0, accel=-8.0), ego_state(15.0),
                      plan(15.0))
  c["stand_still"] = (scene(road, route), still, rest, plan(0.0, accel=2.0))
  # A stopped car 0.5 s (5 m at 10 m/s) ahead of the front bumper, on the path / in the next lane.
  ahead_x = geometry.EGO_FRONT_LENGTH + 0.5 * _V + 2.25
  c["ttc_ahead"] = (scene(road, route, [agent(ahead_x, 0.0)]), cruise, ego, cruise)
  c["ttc_next_lane"] = (scene(road, route, [agent(ahead_x, _LANE)]), cruise, ego, cruise)
  # Braking to a stop 0.4 m short of a stopped car: no collision, but the 0.9 s projection hits it.
  brake = plan(_V, accel=-3.0)
  stop_front = float(np.asarray(tracking.simulate(brake, ego))[-1, tracking.X]) + geometry.EGO_FRONT_LENGTH
  c["near_miss"] = (scene(road, route, [agent(stop_front + 0.4 + 2.25, 0.0)]), brake, ego, brake)
  # Side-swiped by a car merging from the left lane: not at fault while the ego keeps its lane, at fault
  # when the ego straddles two lanes (MULTIPLE_LANES).
  merger = agent(1.0, _LANE, -0.15, speed=_V)
  c["side_swiped_in_lane"] = (scene(road, route, [merger]), cruise, ego, cruise)
  road_s, route_s = _road_and_route(ego_offset=-_LANE / 2)  # the ego rear axle on the lane line
  c["side_swiped_straddling"] = (scene(road_s, route_s, [merger]), cruise, ego, cruise)
  c["straddling_clean"] = (scene(road_s, route_s), cruise, ego, cruise)
  # Rear-ended while driving slowly in lane: the other car is behind -> not at fault.
  c["rear_ended_moving"] = (scene(road, route, [agent(-12.0, 0.0, speed=15.0)]),
                            plan(2.0), ego_state(2.0), plan(2.0))
  # A long stopped vehicle seen at 33..45 deg off the heading when the 0.9 s projection reaches it: a TTC
  # infraction only inside an intersection (ahead means < 30 deg).
  bus = agent(8.5, 5.5, np.pi / 2, length=14.0, width=2.5, valid_from=9, valid_to=10)
  road_j, route_j = _road_and_route(junction=(10.0, 0.0, 0.0, 30.0, 30.0))
  c["side_object_junction"] = (scene(road_j, route_j, [bus]), cruise, ego, cruise)
  c["side_object_no_junction"] = (scene(road, route, [bus]), cruise, ego, cruise)
  c["half_speed"] = (scene(road, route), plan(_V, accel=-1.0), ego, cruise)
  c["tiny_progress"] = (scene(road, route), still, rest, plan(0.0, accel=0.4))
  nan_plan = cruise.copy()
  nan_plan[3, 1] = np.nan
  c["nan"] = (scene(road, route), nan_plan, ego, cruise)
  inf_plan = cruise.copy()
  inf_plan[7, 0] = np.inf
  c["inf"] = (scene(road, route), inf_plan, ego, cruise)
  return c


__all__ = ["Agent", "road_map", "lane_route", "agent", "cone", "scene", "stack", "plan", "ego_state",
           "random_scenes", "catalogue", "SCENE_STEPS"]
