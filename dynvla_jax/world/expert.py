"""The expert driver: a privileged planner in the spirit of NAVSIM's PDM-Closed (Dauner et al. 2023).

At time t the expert forms 15 proposals, IDM longitudinal control along the route centerline at five
fractions of the speed limit times three lateral targets (stay, one lane left, one lane right; lane
changes only where the adjacent lane is a forward lane and the route goes straight), simulates each
for the scene horizon against the logged agents, and keeps the proposal its own safety check ranks
best: no collision (rear-ends and being hit while stopped excepted), every box corner on the drivable
area, progress relative to the best proposal, and a time-to-collision check, weighted as the PDM
Score weights them. Its driving is the ego log; its future is the ground-truth trajectory.

Privileges, as PDM-Closed's are in simulation: the expert reads the agents' logged future. It looks
up to 2 s ahead for anyone entering its corridor (a pedestrian stepping onto the zebra, a car
cutting in after signalling) and treats the stop line as a stopped leader on red, and on yellow when
it can still stop at IDM's comfortable deceleration. Speed is capped ahead of curves so lateral
acceleration and yaw rate stay comfortable, and the acceleration's rate of change is limited.
"""

from __future__ import annotations

from flax import struct
import jax
import jax.numpy as jnp

from dynvla_jax.metrics import pdm
from dynvla_jax.world import agents as agents_lib
from dynvla_jax.world import roads
from dynvla_jax.world import route as route_lib
from dynvla_jax.world import schema
from dynvla_jax.world.vehicle import EGO_FRONT_LENGTH, EGO_WHEELBASE, EGO_WIDTH

SPEED_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)
IDM_ACCEL = 1.5  # m/s^2 (PDM-Closed)
IDM_DECEL = 3.0  # m/s^2 (PDM-Closed)
IDM_MIN_GAP = 1.0  # m (PDM-Closed)
IDM_HEADWAY = 1.5  # s (PDM-Closed)
EMERGENCY_DECEL = 7.0  # m/s^2, the hardest the expert brakes
JERK = 4.0  # m/s^3, rate limit on acceleration changes in normal driving
EMERGENCY_JERK = 15.0  # m/s^3, when IDM asks for more than the comfortable deceleration
LATERAL_ACCEL = 2.5  # m/s^2 curve speed cap
YAW_RATE = 0.75  # rad/s curve speed cap
CURVE_DECEL = 2.0  # m/s^2 used to slow down ahead of curves
LOOKAHEAD_STEPS = (0, 5, 10, 15, 20)  # states ahead (0.1 s each) scanned for agents entering the corridor
CORRIDOR_MARGIN = 0.3  # m added to half widths for the corridor test
LANE_CHANGE_PENALTY = 0.12  # score handicap of a lane change, so the expert keeps its lane on ties
SCORE_STEPS = 40  # the 4 s the PDM Score evaluates


@struct.dataclass
class EgoLog:
  """The ego over N states: rear-axle pose and longitudinal dynamics. Every field is [N]."""

  x: jax.Array
  y: jax.Array
  heading: jax.Array
  speed: jax.Array
  accel: jax.Array
  yaw_rate: jax.Array


def _smoothstep(x):
  x = jnp.clip(x, 0.0, 1.0)
  return x * x * (3.0 - 2.0 * x)


def _project_agents(route: jax.Array, log: agents_lib.AgentLog, length: jax.Array, width: jax.Array):
  """Agents on the route: arc length, lateral offset, extents along / across it, speed along it."""
  pts = jnp.stack([log.x, log.y], axis=-1)
  u, d, h_route = route_lib.project(route, pts)
  rel = log.heading - h_route
  e_u = 0.5 * (jnp.abs(length * jnp.cos(rel)) + jnp.abs(width * jnp.sin(rel)))
  e_d = 0.5 * (jnp.abs(length * jnp.sin(rel)) + jnp.abs(width * jnp.cos(rel)))
  v_u = log.vx * jnp.cos(h_route) + log.vy * jnp.sin(h_route)
  return u, d, e_u, e_d, v_u


def speed_cap_profile(route: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Curvature [N] and the curve speed cap [N] at every dense route point.

  The cap at u is min over u' in [u, u + 40 m] of sqrt(v_curve(u')^2 + 2 b (u' - u)): the fastest
  speed from which the car can still slow to every curve speed ahead at ``CURVE_DECEL``.
  """
  kappa = route_lib.curvature_at(route, jnp.arange(route.shape[0]) * route_lib.ROUTE_DU)
  k = jnp.abs(kappa) + 1e-4
  v_curve = jnp.minimum(jnp.sqrt(LATERAL_ACCEL / k), YAW_RATE / k)
  n = route.shape[0]
  cap = jnp.full((n,), jnp.inf)
  for ahead in range(0, 41, 5):
    idx = jnp.minimum(jnp.arange(n) + int(ahead / route_lib.ROUTE_DU), n - 1)
    cap = jnp.minimum(cap, jnp.sqrt(v_curve[idx] ** 2 + 2 * CURVE_DECEL * ahead))
  return kappa, cap


def _lookup(profile: jax.Array, u: jax.Array) -> jax.Array:
  i = jnp.clip(jnp.round(u / route_lib.ROUTE_DU).astype(jnp.int32), 0, profile.shape[0] - 1)
  return profile[i]


def _window(x: jax.Array, k0: int, n: int) -> jax.Array:
  """[n + 1, len(LOOKAHEAD_STEPS), ...] slices x[k0 + i + m] (clamped to the last state)."""
  last = x.shape[0] - 1
  idx = [[min(k0 + i + m, last) for m in LOOKAHEAD_STEPS] for i in range(n + 1)]
  return x[jnp.asarray(idx)]


def _rollout(route, profiles, proj, valid, light, stop_u, offset, lc_length, v_des, u0, v0, a0, k0: int,
             n: int, offset0=None, lc_start=None):
  """IDM along the route with a lateral offset profile, from state (u0, v0, a0) at step k0.

  The lateral offset moves smoothly from 0 (on the route) to ``offset`` over ``lc_length`` metres from
  u0. A closed-loop planner, whose car need not be on the route, may start the move from another
  offset (``offset0``) and at another arc length (``lc_start``, e.g. where a lane change it is still
  carrying out began). None, the default, is the open-loop case (traced exactly as before).

  The agents each step reads (now and LOOKAHEAD_STEPS ahead) are sliced before the scan, so the
  loop body does no dynamic indexing into the log.
  """
  kappa_profile, cap_profile = profiles
  u_a, d_a, e_u, e_d, v_a = proj
  last = u_a.shape[0] - 1
  xs = (_window(u_a, k0, n), _window(d_a, k0, n), _window(e_u, k0, n), _window(e_d, k0, n),
        _window(v_a, k0, n), _window(valid, k0, n), v_a[jnp.minimum(jnp.arange(n + 1) + k0, last)],
        light[jnp.minimum(jnp.arange(n + 1) + k0, last)])

  start = u0 if lc_start is None else lc_start

  def lateral(u):
    if offset0 is None:
      return offset * _smoothstep((u - start) / lc_length)
    return offset0 + (offset - offset0) * _smoothstep((u - start) / lc_length)

  def step(carry, x):
    u, v, a = carry
    ua, da, eu, ed, va, ok_a, va_now, lt = x  # [M, A] each (va_now [A], lt [])
    # Leader: the nearest agent in the corridor now or within the look-ahead window. The path's
    # offset where it reaches the agent's near end decides whether the agent blocks it.
    near = ua - eu
    in_corridor = jnp.abs(da - lateral(near)) < ed + 0.5 * EGO_WIDTH + CORRIDOR_MARGIN
    gaps = jnp.where(ok_a & in_corridor & (ua > u), near - (u + EGO_FRONT_LENGTH), 1e4).reshape(-1)
    lookahead = jnp.asarray(LOOKAHEAD_STEPS)[:, None] > 0
    speeds = jnp.where(lookahead, jnp.minimum(va, va_now[None]), va).reshape(-1)
    j = jnp.argmin(gaps)
    gap, v_lead = gaps[j], jnp.maximum(speeds[j], 0.0)
    # Stop line on red, and on yellow while a comfortable stop is still possible.
    line_gap = stop_u - (u + EGO_FRONT_LENGTH)
    stop = (line_gap > -0.5) & ((lt == 3) | ((lt == 2) & (line_gap > v * v / (2 * IDM_DECEL))))
    use_line = stop & (line_gap < gap)
    gap = jnp.where(use_line, line_gap, gap)
    v_lead = jnp.where(use_line, 0.0, v_lead)
    v0_eff = jnp.maximum(jnp.minimum(v_des, _lookup(cap_profile, u)), 0.1)
    s_star = IDM_MIN_GAP + jnp.maximum(0.0, v * IDM_HEADWAY + v * (v - v_lead) / (2 * jnp.sqrt(IDM_ACCEL * IDM_DECEL)))
    a_idm = IDM_ACCEL * (1 - (v / v0_eff) ** 4 - (s_star / jnp.maximum(gap, 0.1)) ** 2)
    a_idm = jnp.clip(a_idm, -EMERGENCY_DECEL, IDM_ACCEL)
    jerk = jnp.where(a_idm < -IDM_DECEL, EMERGENCY_JERK, JERK) * 0.1
    a_new = a + jnp.clip(a_idm - a, -jerk, jerk)
    a_new = jnp.where((v <= 0.0) & (a_new < 0), 0.0, a_new)
    v_new = jnp.maximum(v + a_new * 0.1, 0.0)
    du = 0.5 * (v + v_new) * 0.1 / jnp.maximum(1.0 - _lookup(kappa_profile, u) * lateral(u), 0.5)
    return (u + du, v_new, a_new), (u, v, a)

  _, (u, v, a) = jax.lax.scan(step, (u0, v0, a0), xs)
  o = lateral(u)
  pose = route_lib.pose_at(route, u, o)
  # Heading of the offset path: the route's heading plus the slope of the offset.
  x = jnp.clip((u - start) / lc_length, 0, 1)
  slope = (offset if offset0 is None else offset - offset0) * 6.0 * x * (1 - x) / lc_length
  heading = roads.wrap_angle(pose[:, 2] + jnp.arctan(slope))
  return u, v, a, jnp.stack([pose[:, 0], pose[:, 1], heading], -1), o


def _states(pose: jax.Array, speed: jax.Array, accel: jax.Array) -> jax.Array:
  """NAVSIM-layout states [SCORE_STEPS + 1, 11] (tracking.STATE_NAMES) of one proposal, so that the
  PDM scorer ranks it exactly as it will score the ground truth. Like the bicycle model, the
  rear-axle velocity and acceleration are longitudinal (vy = ay = 0)."""
  n = SCORE_STEPS + 1
  pose, speed, accel = pose[:n], speed[:n], accel[:n]
  yaw_rate = roads.wrap_angle(jnp.diff(pose[:, 2], append=pose[-1:, 2])) / 0.1
  yaw_rate = yaw_rate.at[-1].set(yaw_rate[-2])
  yaw_acc = jnp.diff(yaw_rate, append=yaw_rate[-1:]) / 0.1
  steer = jnp.arctan(EGO_WHEELBASE * yaw_rate / jnp.maximum(speed, 0.5))
  steer_rate = jnp.diff(steer, append=steer[-1:]) / 0.1
  z = jnp.zeros_like(speed)
  return jnp.stack([pose[:, 0], pose[:, 1], pose[:, 2], speed, z, accel, z, steer, steer_rate, yaw_rate,
                    yaw_acc], -1)


def drive(route, road, log: agents_lib.AgentLog, agent_length, agent_width, light, stop_u, speed_limit,
          u0, v0, lane_change_left, lane_change_right, lane_width, history_steps: int, future_steps: int,
          scene: schema.Scene) -> tuple[EgoLog, jax.Array]:
  """The ego log over history_steps + future_steps + 1 states, and the chosen proposal's index.

  ``scene`` is the scoring view of the same world from t on (world frame), for the PDM scorer.
  """
  proj = _project_agents(route, log, agent_length, agent_width)
  profiles = speed_cap_profile(route)
  valid = log.valid
  # History: the ego cruises along its lane at its initial speed (reacting to its leader).
  hu, hv, ha, hpose, _ = _rollout(route, profiles, proj, valid, light, stop_u, 0.0, 1.0, v0, u0, v0, 0.0, 0,
                                  history_steps)
  u_t, v_t, a_t = hu[-1], hv[-1], ha[-1]
  fractions = jnp.asarray(SPEED_FRACTIONS, jnp.float32)
  offsets = jnp.asarray([0.0, 1.0, -1.0], jnp.float32) * lane_width
  allowed_o = jnp.stack([jnp.bool_(True), lane_change_left, lane_change_right]).astype(jnp.float32)
  frac_g, off_g = jnp.meshgrid(fractions, offsets, indexing="ij")
  allowed_g = jnp.broadcast_to(allowed_o[None, :], frac_g.shape)
  frac_g, off_g, allowed_g = frac_g.reshape(-1), off_g.reshape(-1), allowed_g.reshape(-1)
  lc_length = jnp.maximum(25.0, 3.0 * v_t)

  def one(frac, off):
    return _rollout(route, profiles, proj, valid, light, stop_u, off, lc_length, frac * speed_limit, u_t, v_t, a_t,
                    history_steps, future_steps)

  pu, pv, pa, ppose, _ = jax.vmap(one)(frac_g, off_g)
  # Rank the proposals with the PDM Score itself (as PDM-Closed does), EP relative to the best one.
  states = jax.vmap(_states)(ppose, pv, pa)
  results = jax.vmap(lambda st: pdm.score_states_one(st, scene, jnp.float32(0.0))[0])(states)
  safe = results.nc * results.dac * allowed_g
  p = results.progress * safe
  best = jnp.max(p)
  ep = jnp.where(best > 5.0, p / jnp.maximum(best, 1e-6), 1.0)
  score = safe * (5 * ep + 5 * results.ttc + 2 * results.comfort) / 12 - LANE_CHANGE_PENALTY * (off_g != 0)
  # Nothing safe: keep the proposal that stays collision-free longest, preferring slower ones.
  fallback = results.nc + 0.5 * results.dac + allowed_g - 0.01 * frac_g
  choice = jnp.where(jnp.any(safe > 0), jnp.argmax(score), jnp.argmax(fallback))
  fv, fa, fpose = pv[choice], pa[choice], ppose[choice]
  pose = jnp.concatenate([hpose[:-1], fpose], axis=0)
  speed = jnp.concatenate([hv[:-1], fv])
  accel = jnp.concatenate([ha[:-1], fa])
  dh = roads.wrap_angle(jnp.diff(pose[:, 2])) / 0.1
  yaw_rate = jnp.concatenate([dh, dh[-1:]])
  return EgoLog(x=pose[:, 0], y=pose[:, 1], heading=pose[:, 2], speed=speed, accel=accel,
                yaw_rate=yaw_rate), choice
