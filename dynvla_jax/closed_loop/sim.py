"""The closed-loop simulator: routes, the reactive world step, infractions, sensors and the expert.

DynVLA (seeds/000_4e724676378177d8.txt, Sec. 4) is evaluated closed loop on Bench2Drive (Jia et al.
2024), where the planner drives and the world reacts. Here one route is one world scenario
(``world.scenario.sample``) and everything is a pure function of per-route pytrees, jit-compiled and
vmapped over routes (gymnax-style ``init`` / ``step``):

* ``sample_scenarios`` / ``init_route``: the scenario, the closed-loop light cycle and brake release
  (``ClosedLoopConfig``), and the scripted prefix -- the ego cruises along its lane from the scenario's
  first state for
  ``frame_dt`` seconds (IDM behind its leader, as the dataset's history) while the agents react to it
  -- giving the ``SimState`` at the takeover (t = 0, the time the scenario's events are built around).
* ``advance``: the ego tracks an 8-pose plan (ego frame at the replanning time) for ``replan_s`` with the
  PDM Score's controller (``metrics.tracking``: nuPlan's LQR on the kinematic bicycle, same step
  function), carrying the full 11-dimensional vehicle state (steering angle included) from plan to
  plan; the agents are stepped at 10 Hz from their current state with IDM, and treat the ego as a
  road user in their lane (``world.agents.simulate`` with ``init``); route progress and infractions
  are accounted for at every step.
* ``observe`` / ``bev``: the camera image and BEV the policy sees, rendered at the current state.
* ``expert_plan``: the privileged expert, ``world.expert``'s PDM-Closed-style planner made fit for closed
  loop: it forecasts the agents from their current state with the world's own agent model (agents
  waiting now are forecast reacting to the ego, so a car that yields to it is not predicted to drive
  through it), ranks its 15 IDM proposals with the PDM Score, and remembers the lateral move it chose,
  so that a lane change is carried on along one curve instead of being restarted from the car's
  lagging position every 0.5 s (with a small bonus for keeping it: hysteresis). Near its lane it plans
  from the lane centre, so the tracker corrects drift at once, and it takes curves slower than the
  open-loop expert (``speed_cap_profile``), because the PDM tracker lags on the world's tight turns.
  Measured on the 160 `small` routes: Driving Score 99.0, Success Rate 98.1%.

Infractions (``metrics.bench2drive.INFRACTIONS``), each counted per occurrence (a new contact):

* collisions: the ego box starts to overlap an agent's box while the ego moves (> 0.05 m/s) and the
  agent is not behind it (NAVSIM's not-at-fault rules: a road user that drives into a standing ego or
  into its rear is not the ego's infraction). Pedestrians are "pedestrian"; cars, parked cars and
  cyclists "vehicle" (CARLA's bicycles are vehicles); cones "static".
* off road: a tyre of the ego leaves the drivable area: it strikes the kerb or runs onto the pavement or
  verge (a collision with the layout in CARLA). Tyres, not the box corners NAVSIM's DAC uses, because
  the PDM Score's tracker swings the body's corners a few decimetres over the kerb on the world's
  tightest turns even when it follows the lane centre exactly (measured: 0.5 m lag at 3 m/s through a
  kerb-to-kerb right turn), which CARLA's leaderboard would not call an infraction either.
* red light: the front-bumper centre crosses the stop line while the light is red.
* timeout: the route is not completed within ``duration_s``, or the ego stood still for ``blocked_s``.

Route completion is the furthest route arc length reached by the rear axle (while within
``deviation_m`` of the route) over ``route_length_m``; leaving the route by more than ``deviation_m`` ends
it. The distance driven with the box centre outside the route's lanes (off the carriageway, or in a lane
whose direction opposes the route's) is accumulated for Bench2Drive's outside-lanes factor.
"""

from __future__ import annotations

import functools

from flax import struct
import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax.closed_loop.config import ClosedLoopConfig
from dynvla_jax.metrics import baselines
from dynvla_jax.metrics import bench2drive
from dynvla_jax.metrics import geometry
from dynvla_jax.metrics import pdm
from dynvla_jax.metrics import tracking
from dynvla_jax.world import agents as agents_lib
from dynvla_jax.world import config as wconfig
from dynvla_jax.world import expert
from dynvla_jax.world import generate as gen
from dynvla_jax.world import render
from dynvla_jax.world import roads
from dynvla_jax.world import route as route_lib
from dynvla_jax.world import scenario as scenario_lib
from dynvla_jax.world import schema
from dynvla_jax.world import text
from dynvla_jax.world.config import SIM_DT, TRAJ_DT, TRAJ_LEN
from dynvla_jax.world.vehicle import EGO_FRONT_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WHEELBASE

EGO_TRACK = 1.73  # m between the Pacifica's left and right tyres (for the off-road test)
# The closed-loop expert (``expert_plan``).
CURVE_LATERAL_ACCEL = 1.5  # m/s^2 curve speed cap (the open-loop expert: 2.5)
CURVE_YAW_RATE = 0.5  # rad/s (open loop: 0.75)
CURVE_HOLD_M = 10.0  # m past a curve the curve's cap still holds
EXPERT_ANCHOR_LANES = 0.4  # within this many lane widths of its lane, the expert plans from its centre
EXPERT_KEEP_BONUS = 0.1  # score bonus of proposals that keep a lane change chosen at the previous call
FORECAST_WAITING_SPEED = 0.5  # m/s: agents slower than this are forecast reacting to the ego
EXPERT_MEMORY0 = (0.0, 0.0, -1e3, 1.0)  # (target, start offset, start arc length, length): no move
STOPPED_SPEED = 0.05  # m/s: an ego at or below it is standing (NAVSIM's ego-stopped threshold)
STILL_SPEED = 0.1  # m/s: below it the ego counts as standing still for the blocked rule
ROUTE_STREAM = 0x0C105ED  # fold_in tag of the route keys' stream (the world's keys are fold_in(seed, i))
(I_PED, I_VEH, I_STATIC, I_OFFROAD, I_RED, I_TIMEOUT) = range(len(bench2drive.INFRACTIONS))
assert bench2drive.INFRACTIONS[I_TIMEOUT] == "timeout" and bench2drive.INFRACTIONS[I_PED] == (
    "collision_pedestrian")


@struct.dataclass
class Route:
  """What stays fixed along one route."""

  scenario: scenario_lib.Scenario  # with the closed-loop light cycle
  profiles: tuple  # (curvature [ROUTE_DENSE], curve speed cap [ROUTE_DENSE]) of the route
  instruction: jax.Array  # int32 [text.MAX_WORDS] the instruction the policy reads
  start_u: jax.Array  # route arc length of the rear axle at the takeover
  family: jax.Array  # int32 index into config.FAMILIES


@struct.dataclass
class SimState:
  """The world and the route's bookkeeping at one time (add a leading axis for a batch of routes)."""

  t: jax.Array  # s since the takeover
  ego: jax.Array  # [11] vehicle state, tracking.STATE_NAMES layout, world frame
  agent_s: jax.Array  # [A] arc length of each agent on its road
  agent_v: jax.Array  # [A] speed
  agents: agents_lib.AgentLog  # the agents now (every field [A])
  progress: jax.Array  # m: furthest route arc length reached beyond start_u
  counts: jax.Array  # int32 [len(INFRACTIONS)] occurrences
  overlap: jax.Array  # bool [A] the ego box overlaps the agent (for new contacts)
  off_road: jax.Array  # bool: a tyre is off the drivable area (for new occurrences)
  distance: jax.Array  # m driven (box centre)
  outside: jax.Array  # m driven outside the route's lanes
  still: jax.Array  # s standing still
  done: jax.Array  # bool: the route has ended (completed, deviated or blocked)
  completed: jax.Array  # bool
  deviated: jax.Array  # bool
  blocked: jax.Array  # bool
  end_t: jax.Array  # s: time the route ended (duration_s if it ran out of time)


# Route keys -----------------------------------------------------------------------------------------
def route_keys(cfg: ClosedLoopConfig) -> tuple[jax.Array, np.ndarray]:
  """PRNG keys [N, 2] and family indices [N] of the held-out routes.

  Keys come from their own stream, fold_in(fold_in(PRNGKey(seed), ROUTE_STREAM), i), so they are not
  keys of any world sample (those are fold_in(PRNGKey(seed), 3 i + split)).
  """
  base = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), ROUTE_STREAM)
  idx = np.arange(cfg.num_routes, dtype=np.uint32)
  keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(idx))
  fam = np.array([wconfig.FAMILIES.index(f) for f in cfg.families], np.int32)
  return keys, fam[np.arange(cfg.num_routes) % len(fam)]


# Helpers --------------------------------------------------------------------------------------------
def _closed_loop_lights(light: scenario_lib.LightPlan, cfg: ClosedLoopConfig) -> scenario_lib.LightPlan:
  """A light that turns red (and in the clip never back) turns green ``red_s`` later."""
  green = jnp.where(jnp.isinf(light.green) & jnp.isfinite(light.red), light.red + cfg.red_s, light.green)
  return light.replace(green=green)


def agent_plan_at(plan: agents_lib.AgentPlan, t: jax.Array, cfg: ClosedLoopConfig) -> agents_lib.AgentPlan:
  """The agents' plan from time t on: scripted hard brakes end ``brake_hold_s`` after the agent would
  have stopped (the world's clips never release them), after which IDM drives on."""
  release = plan.brake_time + plan.v0 / jnp.maximum(plan.brake_decel, 0.1) + cfg.brake_hold_s
  return plan.replace(brake_time=jnp.where(t >= release, jnp.inf, plan.brake_time))


def _relative(origin: jax.Array, poses: jax.Array) -> jax.Array:
  """Poses [..., 3] in the frame of ``origin`` [3]."""
  c, s = jnp.cos(origin[2]), jnp.sin(origin[2])
  dx, dy = poses[..., 0] - origin[0], poses[..., 1] - origin[1]
  return jnp.stack([c * dx + s * dy, -s * dx + c * dy, roads.wrap_angle(poses[..., 2] - origin[2])], -1)


def _to_world(origin: jax.Array, poses: jax.Array) -> jax.Array:
  """Poses [..., 3] given in the frame of ``origin`` [3], in the world frame."""
  c, s = jnp.cos(origin[2]), jnp.sin(origin[2])
  x, y = poses[..., 0], poses[..., 1]
  return jnp.stack([origin[0] + c * x - s * y, origin[1] + s * x + c * y,
                    roads.wrap_angle(poses[..., 2] + origin[2])], -1)


def _snapshot(log: agents_lib.AgentLog, i) -> agents_lib.AgentLog:
  return jax.tree.map(lambda x: x[i], log)


def _centre_vel(pose: jax.Array, speed: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Box centre [..., 2] and velocity [..., 2] of rear-axle poses [..., 3] moving at ``speed``."""
  u = jnp.stack([jnp.cos(pose[..., 2]), jnp.sin(pose[..., 2])], -1)
  return pose[..., :2] + EGO_REAR_AXLE_TO_CENTER * u, speed[..., None] * u


def ego_state(state: SimState) -> jax.Array:
  """``Sample.ego_state`` [5] = (vx, vy, ax, ay, yaw_rate) of the current vehicle state."""
  e = state.ego
  v, yr = e[tracking.VX], e[tracking.YAW_RATE]
  return jnp.stack([v, jnp.zeros_like(v), e[tracking.AX], v * yr, yr]).astype(jnp.float32)


def speed_cap_profile(route: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Curvature [N] and the closed-loop expert's curve speed cap [N] at every dense route point.

  ``world.expert.speed_cap_profile`` with lower bounds (``CURVE_LATERAL_ACCEL``, ``CURVE_YAW_RATE``),
  and the cap held ``CURVE_HOLD_M`` past each curve, so the car leaves a turn at the turn's speed. In
  closed loop the PDM Score's tracker lags on the world's tightest turns (peak curvature 0.2 / m): at
  the open-loop expert's speeds it swings wide, over-rotates at the exit and puts a wheel on the kerb.
  """
  kappa, _ = expert.speed_cap_profile(route)
  k = jnp.abs(kappa) + 1e-4
  v_curve = jnp.minimum(jnp.sqrt(CURVE_LATERAL_ACCEL / k), CURVE_YAW_RATE / k)
  n = route.shape[0]
  cap = jnp.full((n,), jnp.inf)
  for ahead in range(-int(CURVE_HOLD_M), 41, 5):
    idx = jnp.clip(jnp.arange(n) + int(ahead / route_lib.ROUTE_DU), 0, n - 1)
    cap = jnp.minimum(cap, jnp.sqrt(v_curve[idx] ** 2 + 2 * expert.CURVE_DECEL * max(ahead, 0)))
  return kappa, cap


# Initial state --------------------------------------------------------------------------------------
def sample_scenarios(keys: jax.Array, families: np.ndarray, cfg: ClosedLoopConfig) -> scenario_lib.Scenario:
  """The routes' scenarios (``world.scenario.sample``), batched [N].

  One unbatched compiled call per route: XLA compiles the scenario sampler about twice as fast
  unbatched as vmapped, and sampling is a negligible part of a run.
  """
  fn = _sampler(cfg.world_config())
  out = [fn(keys[i], jnp.int32(f)) for i, f in enumerate(np.asarray(families))]
  return jax.tree.map(lambda *xs: jnp.stack(xs), *out)


@functools.lru_cache(maxsize=8)
def _sampler(w: wconfig.WorldConfig):
  return jax.jit(lambda k, f: scenario_lib.sample(k, f, w))


def init_route(sc: scenario_lib.Scenario, cfg: ClosedLoopConfig
               ) -> tuple[Route, SimState, tuple[jax.Array, agents_lib.AgentLog]]:
  """One route from its scenario: (Route, SimState at the takeover, prefix).

  ``prefix`` = (ego poses [frames_back, 3], agent snapshots [frames_back, A]) at the replanning times
  of the scripted prefix (-frame_dt, -frame_dt + replan_s, ...): the policy's earlier camera frames.
  """
  w = cfg.world_config()
  family = sc.family
  sc = sc.replace(light=_closed_loop_lights(sc.light, cfg))
  hist = w.history_steps
  t0 = -hist * SIM_DT
  times = t0 + SIM_DT * jnp.arange(hist + 1, dtype=jnp.float32)
  light = sc.light.state(times)
  # The scripted prefix, as the dataset's history: IDM along the route at the initial speed against the
  # non-reactive agents, then the agents re-simulated reacting to it.
  log = agents_lib.simulate(sc.plan, sc.road, sc.stop_s, light, t0, SIM_DT, hist + 1)
  profiles = expert.speed_cap_profile(sc.route)
  proj = expert._project_agents(sc.route, log, sc.plan.length, sc.plan.width)
  hu, hv, ha, hpose, _ = expert._rollout(sc.route, profiles, proj, log.valid, light, sc.stop_u, 0.0, 1.0,
                                         sc.ego_v0, sc.ego_u0, sc.ego_v0, 0.0, 0, hist)
  centre, vel = _centre_vel(hpose, hv)
  log, (s, v) = agents_lib.simulate(sc.plan, sc.road, sc.stop_s, light, t0, SIM_DT, hist + 1,
                                    ego=(centre, vel), return_frenet=True)
  pose = hpose[hist]
  speed = hv[hist]
  yaw_rate = roads.wrap_angle(hpose[hist, 2] - hpose[hist - 1, 2]) / SIM_DT
  moving = speed > tracking.MIN_SPEED_FOR_STEERING
  steer = jnp.where(moving, jnp.arctan(EGO_WHEELBASE * yaw_rate / jnp.where(moving, speed, 1.0)), 0.0)
  z = jnp.zeros_like(speed)
  ego = jnp.stack([pose[0], pose[1], pose[2], speed, z, ha[hist], z, steer, z, yaw_rate, z]).astype(jnp.float32)
  snap = _snapshot(log, hist)
  road = sc.road
  state = SimState(
      t=jnp.float32(0.0), ego=ego, agent_s=s[hist], agent_v=v[hist], agents=snap,
      progress=jnp.float32(0.0), counts=jnp.zeros(len(bench2drive.INFRACTIONS), jnp.int32),
      overlap=_overlaps(ego, agent_boxes_of(sc, snap), snap.valid),
      off_road=_off_road(road, pose),
      distance=jnp.float32(0.0), outside=jnp.float32(0.0), still=jnp.float32(0.0),
      done=jnp.bool_(False), completed=jnp.bool_(False), deviated=jnp.bool_(False), blocked=jnp.bool_(False),
      end_t=jnp.float32(cfg.duration_s))
  instr = text.instruction(sc.command, sc.speed_limit, road.has_junction)
  route = Route(scenario=sc, profiles=speed_cap_profile(sc.route), instruction=instr, start_u=hu[hist],
                family=family.astype(jnp.int32))
  idx = jnp.arange(cfg.frames_back) * cfg.replan_steps
  return route, state, (hpose[idx], _snapshot(log, idx))


def agent_boxes_of(sc: scenario_lib.Scenario, log: agents_lib.AgentLog) -> jax.Array:
  """Agent boxes [..., A, 5] (world frame) of agent states ``log``."""
  shp = log.x.shape
  return jnp.stack([log.x, log.y, log.heading, jnp.broadcast_to(sc.plan.length, shp),
                    jnp.broadcast_to(sc.plan.width, shp)], -1)


def wheels(pose: jax.Array) -> jax.Array:
  """Tyre contact points [4, 2] of the ego at rear-axle pose [3]: rear and front axle, +-TRACK / 2."""
  c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
  lon = jnp.array([0.0, 0.0, EGO_WHEELBASE, EGO_WHEELBASE])
  lat = 0.5 * EGO_TRACK * jnp.array([1.0, -1.0, 1.0, -1.0])
  return jnp.stack([pose[0] + c * lon - s * lat, pose[1] + s * lon + c * lat], -1)


def _off_road(road: roads.RoadMap, pose: jax.Array) -> jax.Array:
  return ~jnp.all(roads.drivable(road, wheels(pose)))


def _overlaps(ego: jax.Array, boxes: jax.Array, valid: jax.Array) -> jax.Array:
  return geometry.boxes_intersect(geometry.ego_box(ego[:3])[None], boxes) & valid


# Route lanes ----------------------------------------------------------------------------------------
def outside_route_lanes(road: roads.RoadMap, route: jax.Array, point: jax.Array) -> jax.Array:
  """Whether ``point`` [2] lies outside the route's lanes: off every carriageway and the junction, or in
  a lane whose travel direction opposes the route's there (the oncoming side)."""
  s, d = roads.road_frenet(road, point)  # [R]
  on = roads.on_roads(road, s, d)
  lane_heading = road.pose[:, 2] + road.curvature * s + jnp.where(d > 0.0, jnp.pi, 0.0)
  _, _, route_heading = route_lib.project(route, point)
  oncoming = jnp.cos(lane_heading - route_heading) < 0.0
  first = jnp.argmax(on)
  in_lanes = roads.in_junction(road, point) | (jnp.any(on) & ~oncoming[first])
  return ~in_lanes


# One replanning interval ----------------------------------------------------------------------------
def track(plan: jax.Array, ego: jax.Array, steps: int) -> jax.Array:
  """The vehicle states [steps, 11] (world frame) after tracking ``plan`` [8, 3] (frame of ``ego``) for
  ``steps`` control steps from the full state ``ego`` [11], with NAVSIM's LQR + kinematic bicycle
  (``metrics.tracking``, the controller of the PDM Score). A non-finite plan is replaced by standing
  still."""
  bad = ~jnp.all(jnp.isfinite(plan)) | jnp.any(jnp.abs(plan) > pdm.MAX_ABS_POSE)
  plan = jnp.where(bad, 0.0, plan)
  poses = tracking.interpolate(plan)
  speed, curvature = tracking.reference_profiles(poses)
  n = speed.shape[0]
  idx = np.arange(n)
  ref_speed = speed[np.minimum(idx + tracking.TRACKING_HORIZON, n - 1)]
  ref_curv = curvature[np.minimum(idx[:, None] + np.arange(tracking.TRACKING_HORIZON)[None], n - 1)]
  curv_sums = ref_curv @ jnp.asarray(tracking._horizon_constants()[0])
  # (Built with concatenate, not ``.at[].set``: XLA on CPU fused an in-place update of the scan output
  # with reads of the same buffer under jit + vmap, so the y row read the already rotated x.)
  local0 = jnp.concatenate([jnp.zeros((3,), ego.dtype), ego[3:]])

  def body(state, xs):
    new = tracking._step(state, *xs)
    return new, new

  _, local = jax.lax.scan(body, local0, (poses[:steps], ref_speed[:steps], curv_sums[:steps]))
  return jnp.concatenate([_to_world(ego[:3], local[:, :3]), local[:, 3:]], axis=-1)


def advance(route: Route, state: SimState, plan: jax.Array, cfg: ClosedLoopConfig
            ) -> tuple[SimState, jax.Array]:
  """Drive one replanning interval: (new state, ego states [replan_steps, 11] in the world frame).

  ``plan`` [8, 3] is in the ego frame of ``state``. A route that has ended stays as it is.
  """
  k = cfg.replan_steps
  sc = route.scenario
  egos = track(plan, state.ego, k)  # states after 1 .. k steps
  all_ego = jnp.concatenate([state.ego[None], egos], 0)  # [k + 1, 11]
  centre, vel = _centre_vel(all_ego[:, :3], all_ego[:, tracking.VX])
  times = state.t + SIM_DT * jnp.arange(k + 1, dtype=jnp.float32)
  light = sc.light.state(times)
  log, (s, v) = agents_lib.simulate(agent_plan_at(sc.plan, state.t, cfg), sc.road, sc.stop_s, light, state.t,
                                    SIM_DT, k + 1, ego=(centre, vel), init=(state.agent_s, state.agent_v),
                                    return_frenet=True)
  boxes = agent_boxes_of(sc, log)  # [k + 1, A, 5]
  kind = sc.plan.kind
  vehicle_like = (kind == schema.VEHICLE) | (kind == schema.CYCLIST)
  road = sc.road
  stop_line = road.stop_line

  def account(carry, j):
    prev_ego, cur_ego = all_ego[j - 1], all_ego[j]
    snap = _snapshot(log, j)
    overlap = _overlaps(cur_ego, boxes[j], snap.valid)
    new = overlap & ~carry.overlap
    speed = cur_ego[tracking.VX]
    c, s_ = jnp.cos(cur_ego[2]), jnp.sin(cur_ego[2])
    _, behind = geometry.ahead_behind(cur_ego[0], cur_ego[1], c, s_, boxes[j, :, 0], boxes[j, :, 1],
                                      pdm.AHEAD_DEG, pdm.BEHIND_DEG)
    counted = new & (speed > STOPPED_SPEED) & ~behind
    off = _off_road(road, cur_ego[:3])
    front = lambda e: e[:2] + EGO_FRONT_LENGTH * jnp.stack([jnp.cos(e[2]), jnp.sin(e[2])])  # noqa: E731
    crossed = geometry.segments_intersect(front(prev_ego), front(cur_ego), stop_line[0], stop_line[1])
    red = road.has_stop_line & crossed & (light[j - 1] == 3)
    inc = jnp.zeros_like(carry.counts)
    inc = inc.at[I_PED].add(jnp.sum(counted & (kind == schema.PEDESTRIAN)))
    inc = inc.at[I_VEH].add(jnp.sum(counted & vehicle_like))
    inc = inc.at[I_STATIC].add(jnp.sum(counted & (kind == schema.STATIC)))
    inc = inc.at[I_OFFROAD].add((off & ~carry.off_road).astype(jnp.int32))
    inc = inc.at[I_RED].add(red.astype(jnp.int32))
    # Distance, route lanes, progress.
    ds = jnp.linalg.norm(centre[j] - centre[j - 1])
    outside = outside_route_lanes(road, sc.route, centre[j])
    u, d, _ = route_lib.project(sc.route, cur_ego[:2])
    on_route = jnp.abs(d) <= cfg.deviation_m
    progress = jnp.maximum(carry.progress, jnp.where(on_route, u - route.start_u, -jnp.inf))
    still = jnp.where(speed < STILL_SPEED, carry.still + SIM_DT, 0.0)
    completed = progress >= cfg.route_length_m
    deviated = ~on_route
    blocked = still >= cfg.blocked_s
    inc = inc.at[I_TIMEOUT].add((blocked & ~completed).astype(jnp.int32))
    ended = completed | deviated | blocked
    t = state.t + j * SIM_DT
    new_carry = carry.replace(
        t=t, ego=cur_ego, agent_s=s[j], agent_v=v[j], agents=snap, progress=progress,
        counts=carry.counts + inc, overlap=overlap, off_road=off, distance=carry.distance + ds,
        outside=carry.outside + jnp.where(outside, ds, 0.0), still=still, done=ended, completed=completed,
        deviated=deviated & ~completed, blocked=blocked & ~completed, end_t=jnp.where(ended, t, carry.end_t))
    # Once ended, the route's record is frozen (the world keeps moving, but nothing is counted).
    out = jax.tree.map(lambda a, b: jnp.where(carry.done, a, b), carry, new_carry)
    return out, None

  new_state, _ = jax.lax.scan(account, state, jnp.arange(1, k + 1))
  # A route that had ended before this interval does not move at all.
  new_state = jax.tree.map(lambda a, b: jnp.where(state.done, a, b), state, new_state)
  return new_state, egos


def finalize(state: SimState, cfg: ClosedLoopConfig) -> dict[str, jax.Array]:
  """Per-route record at the end of the time budget: completion in [0, 1], counts (a route still running
  gets its timeout), share outside the route lanes, and how it ended."""
  running = ~state.done
  counts = state.counts.at[..., I_TIMEOUT].add(running.astype(jnp.int32))
  completion = jnp.clip(state.progress / cfg.route_length_m, 0.0, 1.0)
  outside = jnp.clip(state.outside / jnp.maximum(state.distance, 1e-6), 0.0, 1.0)
  return {"completion": completion, "counts": counts, "outside_share": outside, "completed": state.completed,
          "deviated": state.deviated, "blocked": state.blocked, "timed_out": running, "end_t": state.end_t,
          "distance": state.distance}


# Sensors --------------------------------------------------------------------------------------------
def _objects(route: Route, log: agents_lib.AgentLog):
  sc = route.scenario
  one = jax.tree.map(lambda x: x[None], log)
  nf_width = sc.road.lanes_fwd[0] * sc.road.lane_width[0]
  return gen._objects(sc, one, jnp.zeros((1,), jnp.int32), nf_width)


def observe_at(route: Route, pose: jax.Array, log: agents_lib.AgentLog, t: jax.Array,
               cfg: ClosedLoopConfig) -> jax.Array:
  """The front camera image uint8 [H, W, 3] from rear-axle ``pose`` [3] with agents ``log`` at time t."""
  w = cfg.world_config()
  obj, kind, color, brake, signal = _objects(route, log)
  rays = jnp.asarray(render.camera_rays(w))
  sc = route.scenario
  return render.render_camera(w, rays, pose, obj[0], kind, color, brake[0], signal[0], sc.road,
                              sc.light.state(t))


def observe(route: Route, state: SimState, cfg: ClosedLoopConfig) -> jax.Array:
  """The camera image uint8 [H, W, 3] at the current state."""
  return observe_at(route, state.ego[:3], state.agents, state.t, cfg)


def bev(route: Route, state: SimState, cfg: ClosedLoopConfig) -> jax.Array:
  """The front-view BEV uint8 [Hb, Wb] (schema.BEV_CLASSES) at the current state."""
  w = cfg.world_config()
  cells = jnp.asarray(render.bev_cells(w))
  sc = route.scenario
  return render.render_bev(w, cells, state.ego[:3], agent_boxes_of(sc, state.agents), sc.plan.kind,
                           state.agents.valid, sc.road)


# Planners in the world ------------------------------------------------------------------------------
def constant_velocity_plan(route: Route, state: SimState, cfg: ClosedLoopConfig) -> jax.Array:
  """NAVSIM's constant-velocity plan [8, 3]: straight ahead at the current speed."""
  del route, cfg
  return baselines.constant_velocity(ego_state(state))


def forecast(route: Route, state: SimState, light: jax.Array, n: int, cfg: ClosedLoopConfig
             ) -> agents_lib.AgentLog:
  """The expert's forecast of the agents over ``n`` states: the world's agent model from their current
  state. Agents that move are forecast as a log (not reacting to the ego, as the open-loop expert
  reads it); agents standing now are forecast reacting to the ego held where it is, so a car waiting
  for the ego is not predicted to drive through it (which would deadlock a turn across its lane)."""
  sc = route.scenario
  plan = agent_plan_at(sc.plan, state.t, cfg)
  init = (state.agent_s, state.agent_v)
  free = agents_lib.simulate(plan, sc.road, sc.stop_s, light, state.t, SIM_DT, n, init=init)
  centre, _ = _centre_vel(state.ego[:3], state.ego[tracking.VX])
  ego = (jnp.broadcast_to(centre, (n, 2)), jnp.zeros((n, 2), jnp.float32))
  held = agents_lib.simulate(plan, sc.road, sc.stop_s, light, state.t, SIM_DT, n, ego=ego, init=init)
  waiting = state.agent_v < FORECAST_WAITING_SPEED
  return jax.tree.map(lambda a, b: jnp.where(waiting, a, b), held, free)


def expert_plan(route: Route, state: SimState, memory: jax.Array, cfg: ClosedLoopConfig
                ) -> tuple[jax.Array, jax.Array]:
  """The privileged expert's plan [8, 3] (ego frame) at the current state, and its new memory.

  ``memory`` [4] = (target offset, start offset, start arc length, length) of the lateral move the
  expert chose at its previous call (``EXPERT_MEMORY0`` at the takeover): a lane change, once begun, is
  continued along the same curve rather than restarted from the car's (lagging) position at every
  call (see the module docstring).
  """
  w = cfg.world_config()
  sc = route.scenario
  n = w.scene_steps  # 51 states: the 5 s the expert and the PDM Score look at
  times = state.t + SIM_DT * jnp.arange(n, dtype=jnp.float32)
  light = sc.light.state(times)
  ego = state.ego
  log = forecast(route, state, light, n, cfg)
  u0, d0, _ = route_lib.project(sc.route, ego[:2])
  v0, a0 = ego[tracking.VX], ego[tracking.AX]
  proj = expert._project_agents(sc.route, log, sc.plan.length, sc.plan.width)
  lane_width = sc.road.lane_width[0]
  target, move_d, move_u, move_len = memory[0], memory[1], memory[2], memory[3]
  fractions = jnp.asarray(expert.SPEED_FRACTIONS, jnp.float32)
  offsets = jnp.asarray([0.0, 1.0, -1.0], jnp.float32) * lane_width  # targets relative to the route lane
  allowed_o = jnp.stack([jnp.bool_(True), sc.lane_change_left, sc.lane_change_right]).astype(jnp.float32)
  frac_g, off_g = jnp.meshgrid(fractions, offsets, indexing="ij")
  allowed_g = jnp.broadcast_to(allowed_o[None, :], frac_g.shape).reshape(-1)
  frac_g, off_g = frac_g.reshape(-1), off_g.reshape(-1)
  lc_length = jnp.maximum(25.0, 3.0 * v0)
  # A proposal towards the lane of the move under way continues that move; any other starts a new one
  # here -- from the centre of the car's lane when it is near it (so the tracker corrects any drift at
  # once), else from where the car is.
  same = jnp.abs(off_g - target) < 0.5 * lane_width
  going = same & (u0 < move_u + move_len)
  anchor = jnp.where(jnp.abs(d0 - target) < EXPERT_ANCHOR_LANES * lane_width, target, d0)
  start_d = jnp.where(going, move_d, anchor)
  start_u = jnp.where(going, move_u, u0)
  length = jnp.where(going, move_len, lc_length)

  def one(frac, off, sd, su, ln):
    return expert._rollout(sc.route, route.profiles, proj, log.valid, light, sc.stop_u, off, ln,
                           frac * sc.speed_limit, u0, v0, a0, 0, n - 1, offset0=sd, lc_start=su)

  _, pv, pa, ppose, _ = jax.vmap(one)(frac_g, off_g, start_d, start_u, length)
  scene = gen.world_scene(sc, log, light, 0, n, w.route_points)
  states = jax.vmap(expert._states)(ppose, pv, pa)
  results = jax.vmap(lambda st: pdm.score_states_one(st, scene, jnp.float32(0.0))[0])(states)
  # The ranking of world.expert.drive, plus a bonus for keeping a lane change already chosen
  # (hysteresis: without it, replanning every 0.5 s flips between overtaking and queueing).
  safe = results.nc * results.dac * allowed_g
  p = results.progress * safe
  best = jnp.max(p)
  ep = jnp.where(best > 5.0, p / jnp.maximum(best, 1e-6), 1.0)
  score = (safe * (5 * ep + 5 * results.ttc + 2 * results.comfort) / 12
           - expert.LANE_CHANGE_PENALTY * (off_g != 0)
           + EXPERT_KEEP_BONUS * (same & (jnp.abs(target) > 0.5 * lane_width)))
  fallback = results.nc + 0.5 * results.dac + allowed_g - 0.01 * frac_g
  choice = jnp.where(jnp.any(safe > 0), jnp.argmax(score), jnp.argmax(fallback))
  stride = int(round(TRAJ_DT / SIM_DT))
  poses = ppose[choice][stride * np.arange(1, TRAJ_LEN + 1)]
  memory = jnp.stack([off_g[choice], start_d[choice], start_u[choice], length[choice]]).astype(jnp.float32)
  return _relative(ego[:3], poses).astype(jnp.float32), memory


def plan_to_world(state: SimState, plan: jax.Array) -> jax.Array:
  """A plan [8, 3] in the ego frame of ``state`` as world poses [8, 3]."""
  return _to_world(state.ego[:3], plan)
