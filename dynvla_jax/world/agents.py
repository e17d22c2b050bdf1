"""Rule-based road users, simulated at 10 Hz in the Frenet frame of their road.

Vehicles follow their lane with IDM (Treiber et al. 2000) behind the nearest road user in their lane
band, stop at the ego's stop line when the light is red or yellow, change lanes on a schedule (the
indicator comes on before the lateral move), and may brake hard on a schedule (brake lights lead the
deceleration slightly, as a driver's foot reaches the pedal). Pedestrians wait at the kerb facing the
road, then cross at walking speed. Static objects and parked cars do not move.

The ego is not an input: the log is non-reactive to it, as NAVSIM's logs are at scoring time.
"""

from __future__ import annotations

from flax import struct
import jax
import jax.numpy as jnp

from dynvla_jax.world import roads
from dynvla_jax.world import schema
from dynvla_jax.world.vehicle import EGO_LENGTH, EGO_WIDTH

IDM_ACCEL = 1.5  # m/s^2
IDM_DECEL = 3.0  # m/s^2, comfortable deceleration b
IDM_MIN_GAP = 2.0  # m
IDM_HEADWAY = 1.2  # s
IDM_MAX_BRAKE = 7.0  # m/s^2, physical limit
BRAKE_LIGHT_DECEL = 0.8  # m/s^2 of deceleration that lights the brake lamps
BRAKE_LIGHT_LEAD = 0.3  # s the lamps light before a scripted hard brake begins
_FAR = 1e4


@struct.dataclass
class AgentPlan:
  """Per-agent parameters of one scene; every field is [A]. Times are seconds relative to t."""

  valid: jax.Array  # bool
  kind: jax.Array  # int32 schema.AGENT_TYPES
  road: jax.Array  # int32 road index
  direction: jax.Array  # float32 +1 travels along +s, -1 along -s
  s0: jax.Array  # float32 initial arc length (box centre)
  d0: jax.Array  # float32 initial lateral offset
  v0: jax.Array  # float32 initial speed
  v_des: jax.Array  # float32 desired speed
  length: jax.Array
  width: jax.Array
  height: jax.Array
  color: jax.Array  # int32 palette index
  moving: jax.Array  # bool: False for parked cars and static objects
  obeys_light: jax.Array  # bool: stops at the ego road's stop line on red / yellow
  lc_indicator: jax.Array  # float32 time the indicator comes on (inf: never)
  lc_start: jax.Array  # float32 time the lateral move starts
  lc_duration: jax.Array  # float32 s
  lc_target: jax.Array  # float32 target lateral offset
  brake_time: jax.Array  # float32 time a scripted hard brake starts (inf: never)
  brake_decel: jax.Array  # float32 m/s^2
  walk_time: jax.Array  # float32 time a pedestrian starts crossing (inf: never)
  walk_speed: jax.Array  # float32 m/s along d (signed)
  walk_end: jax.Array  # float32 lateral offset where the crossing ends
  hazard: jax.Array  # bool: hazard lights (both indicators)


@struct.dataclass
class AgentLog:
  """Simulated agents over N steps; every field is [N, A]."""

  x: jax.Array
  y: jax.Array
  heading: jax.Array
  vx: jax.Array
  vy: jax.Array
  brake: jax.Array  # bool
  signal: jax.Array  # int32 0 off, 1 left, 2 right, 3 hazard
  valid: jax.Array  # bool


def _smoothstep(x: jax.Array) -> jax.Array:
  x = jnp.clip(x, 0.0, 1.0)
  return x * x * (3.0 - 2.0 * x)


def simulate(plan: AgentPlan, road: roads.RoadMap, stop_s: jax.Array, light: jax.Array, t0: float,
             dt: float, steps: int, ego: tuple[jax.Array, jax.Array] | None = None,
             init: tuple[jax.Array, jax.Array] | None = None, return_frenet: bool = False):
  """Roll the agents forward.

  With ``ego`` = (box centre [steps, 2], velocity [steps, 2]) of an already planned ego, vehicles also
  treat the ego as a road user ahead in their lane (they slow down behind it and do not drive into
  it), as the drivers in a real log react to the car that recorded it.

  Args:
    plan: per-agent parameters.
    road: the scene's roads (agents move in Frenet coordinates of ``road.pose[plan.road]``).
    stop_s: arc length of the stop line on road 0 (inf: none).
    light: int32 [steps] light state of the ego road (schema.LIGHT_STATES) at each step.
    t0: time of step 0 relative to t (negative: the history).
    dt: step length.
    steps: number of states to produce.
    init: optional (arc length [A], speed [A]) at step 0 instead of the plan's (s0, v0): lets a
      closed-loop simulator continue the agents from their current state.
    return_frenet: also return (arc length, speed), each [steps, A], of every state.

  Returns:
    The ``AgentLog``, or (log, (s, v)) with ``return_frenet``.
  """
  lane_w = road.lane_width[plan.road]
  times = t0 + dt * jnp.arange(steps, dtype=jnp.float32)

  def lateral(t):
    """Lateral offset and its rate at time t (lane changes and pedestrian crossings are scheduled)."""
    lc = _smoothstep((t - plan.lc_start) / plan.lc_duration)
    x = jnp.clip((t - plan.lc_start) / plan.lc_duration, 0.0, 1.0)
    dlc = jnp.where((x > 0) & (x < 1), 6.0 * x * (1 - x) / plan.lc_duration, 0.0)
    d_veh = plan.d0 + (plan.lc_target - plan.d0) * lc
    ddot_veh = (plan.lc_target - plan.d0) * dlc
    walked = jnp.maximum(t - plan.walk_time, 0.0) * plan.walk_speed
    span = plan.walk_end - plan.d0
    walked = jnp.where(span >= 0, jnp.minimum(walked, span), jnp.maximum(walked, span))
    walking = (t >= plan.walk_time) & (jnp.abs(walked) < jnp.abs(span))
    is_ped = plan.kind == schema.PEDESTRIAN
    d = jnp.where(is_ped, plan.d0 + walked, d_veh)
    ddot = jnp.where(is_ped, jnp.where(walking, plan.walk_speed, 0.0), ddot_veh)
    return d, ddot

  if ego is None:
    ego_s = jnp.full((steps, road.valid.shape[0]), jnp.inf)
    ego_d = ego_s
    ego_v = jnp.zeros_like(ego_s)
  else:
    centre, vel = ego
    ego_s, ego_d = jax.vmap(roads.frenet, in_axes=(0, 0, None), out_axes=1)(road.pose, road.curvature, centre)
    road_heading = road.pose[None, :, 2] + road.curvature[None] * ego_s
    ego_v = vel[:, None, 0] * jnp.cos(road_heading) + vel[:, None, 1] * jnp.sin(road_heading)

  def idm_accel(s, v, d, t, red, ego_now):
    # Leaders: road users on the same road ahead in the same lane band.
    ahead = plan.direction[:, None] * (s[None, :] - s[:, None])  # [i, j] j ahead of i along i's travel
    same_lane = jnp.abs(d[None, :] - d[:, None]) < 0.6 * lane_w[:, None]
    same_road = plan.road[None, :] == plan.road[:, None]
    other = ~jnp.eye(s.shape[0], dtype=bool)
    cand = plan.valid[None, :] & same_road & same_lane & other & (ahead > 0)
    # Pedestrians cross perpendicular to the lane: their extent along s is their width.
    ext_j = jnp.where(plan.kind == schema.PEDESTRIAN, plan.width, plan.length)
    gap = ahead - 0.5 * (plan.length[:, None] + ext_j[None, :])
    gap = jnp.where(cand, gap, _FAR)
    lead = jnp.argmin(gap, axis=1)
    gap_min = jnp.min(gap, axis=1)
    v_lead = jnp.where(plan.moving[lead] & (plan.kind[lead] != schema.PEDESTRIAN), v[lead], 0.0)
    # The ego as a leader (box half length 2.588 m about its centre).
    es, ed, ev = (x[plan.road] for x in ego_now)
    ego_ahead = plan.direction * (es - s)
    ego_gap = ego_ahead - 0.5 * plan.length - 0.5 * EGO_LENGTH
    ego_lead = (ego_ahead > 0) & (jnp.abs(ed - d) < 0.6 * lane_w + 0.5 * EGO_WIDTH) & (ego_gap < gap_min)
    gap_min = jnp.where(ego_lead, ego_gap, gap_min)
    v_lead = jnp.where(ego_lead, jnp.maximum(plan.direction * ev, 0.0), v_lead)
    # The stop line acts as a stopped leader while the light demands it.
    line_gap = stop_s - s - 0.5 * plan.length
    must_stop = plan.obeys_light & (plan.road == 0) & (plan.direction > 0) & red & (line_gap > -0.5)
    use_line = must_stop & (line_gap < gap_min)
    gap_min = jnp.where(use_line, line_gap, gap_min)
    v_lead = jnp.where(use_line, 0.0, v_lead)
    dv = v - v_lead
    s_star = IDM_MIN_GAP + jnp.maximum(0.0, v * IDM_HEADWAY + v * dv / (2.0 * jnp.sqrt(IDM_ACCEL * IDM_DECEL)))
    v_ratio = v / jnp.maximum(plan.v_des, 0.1)
    acc = IDM_ACCEL * (1.0 - v_ratio**4 - (s_star / jnp.maximum(gap_min, 0.2)) ** 2)
    acc = jnp.where(plan.v_des < 0.05, -IDM_MAX_BRAKE, acc)
    scripted = t >= plan.brake_time
    acc = jnp.where(scripted, -plan.brake_decel, acc)
    return jnp.clip(acc, -IDM_MAX_BRAKE, IDM_ACCEL)

  def step(carry, inp):
    s, v = carry
    t, light_t, ego_now = inp
    d, ddot = lateral(t)
    # Red always stops; yellow stops whoever can still stop comfortably.
    line_gap = stop_s - s - 0.5 * plan.length
    can_stop = line_gap > v * v / (2.0 * IDM_DECEL)
    red = (light_t == 3) | ((light_t == 2) & can_stop)
    acc = idm_accel(s, v, d, t, red, ego_now)
    acc = jnp.where(plan.moving & (plan.kind != schema.PEDESTRIAN), acc, 0.0)
    v_new = jnp.maximum(v + acc * dt, 0.0)
    s_new = s + plan.direction * 0.5 * (v + v_new) * dt
    out = (s, v, d, ddot, acc, t)
    return (s_new, v_new), out

  if init is None:
    init = (plan.s0, jnp.where(plan.moving, plan.v0, 0.0))
  _, (s, v, d, ddot, acc, t) = jax.lax.scan(step, init, (times, light, (ego_s, ego_d, ego_v)))
  t = t[:, None]

  # Frenet -> world. Every agent reads its own road's reference line.
  pose = road.pose[plan.road]  # [A, 3]
  kappa = road.curvature[plan.road]
  xyh = jax.vmap(roads.frenet_to_xy, in_axes=(0, 0, 1, 1), out_axes=1)(pose, kappa, s, d)  # [N, A, 3]
  is_ped = plan.kind == schema.PEDESTRIAN
  v_s = plan.direction * v
  travel = jnp.where(plan.direction > 0, 0.0, jnp.pi)
  veh_yaw = jnp.where(v > 0.5, jnp.arctan2(ddot, jnp.abs(v_s) + 1e-6) * plan.direction, 0.0)
  # A pedestrian who will cross faces the road (intent is visible); one on the pavement faces its way.
  crossing_yaw = jnp.where(plan.walk_speed >= 0, 0.5 * jnp.pi, -0.5 * jnp.pi)
  ped_yaw = jnp.where(jnp.isfinite(plan.walk_time), crossing_yaw, travel)
  heading = roads.wrap_angle(xyh[..., 2] + jnp.where(is_ped, ped_yaw, travel + veh_yaw))
  # Velocity in the world frame: road tangent * ds/dt + road normal * dd/dt (the curvature's effect on
  # the tangential speed at offset d is neglected: radii are >= 100 m).
  road_h = xyh[..., 2]
  vx = jnp.cos(road_h) * v_s - jnp.sin(road_h) * ddot
  vy = jnp.sin(road_h) * v_s + jnp.cos(road_h) * ddot
  hard_soon = (t + BRAKE_LIGHT_LEAD >= plan.brake_time) & (v > 0.05)
  stopped_in_traffic = plan.moving & (v < 0.3) & ~is_ped
  brake = ((acc < -BRAKE_LIGHT_DECEL) | hard_soon | stopped_in_traffic) & ~is_ped & (plan.kind == schema.VEHICLE)
  lc_on = (t >= plan.lc_indicator) & (t < plan.lc_start + plan.lc_duration)
  left = (plan.lc_target - plan.d0) * plan.direction > 0
  signal = jnp.where(lc_on, jnp.where(left, 1, 2), 0)
  signal = jnp.where(plan.hazard, 3, signal).astype(jnp.int32)
  valid = jnp.broadcast_to(plan.valid, s.shape)
  far = ~valid
  log = AgentLog(x=jnp.where(far, _FAR, xyh[..., 0]), y=jnp.where(far, _FAR, xyh[..., 1]),
                 heading=heading, vx=jnp.where(far, 0.0, vx), vy=jnp.where(far, 0.0, vy),
                 brake=brake & valid, signal=jnp.where(valid, signal, 0), valid=valid)
  return (log, (s, v)) if return_frenet else log
