"""NAVSIM's PDM simulation in JAX: interpolate a plan to 10 Hz, track it with the LQR controller on the
kinematic bicycle model (Pacifica), and return the 41 simulated ego states the PDM Score reads.

DynVLA (seeds/000_4e724676378177d8.txt) reports NAVSIM's PDMS and uses it as the GRPO reward; NAVSIM
does not score the plan itself but the motion of a car that follows it. This module re-implements,
step for step, NAVSIM v1's ``PDMSimulator`` (``BatchLQRTracker`` + ``BatchKinematicBicycleModel``):

1. ``interpolate``: the current pose (0, 0, 0) is prepended to the 8 planned rear-axle poses
   (0.5 .. 4.0 s) and the 9 knots are linearly interpolated to 0.0 .. 4.0 s every 0.1 s (heading
   unwrapped first), as nuPlan's ``InterpolatedTrajectory``.
2. Reference profiles, fitted once per plan by nuPlan's regularized least squares: speed
   (v0 + integrated accelerations, jerk penalty 1e-4) from the displacements, curvature (k0 +
   integrated curvature rates, penalty 1e-2) from the heading changes. Both normal matrices have
   closed forms here: the speed fit's does not depend on the headings (the unit heading vectors drop
   out), so it is one constant 40 x 40 matrix; the curvature fit, written in the curvature values,
   is tridiagonal and solved by the Thomas algorithm.
3. 40 control steps (``lax.scan``): longitudinal one-step LQR on the speed 10 steps ahead (Q 10,
   R 1), lateral one-step LQR on (lateral error, heading error, steering) over a 10-step linearized
   horizon (Q diag(1, 10, 0), R 1) -- the 10-step products of the 3 x 3 transition matrices are
   evaluated in closed form (polynomials in the speed and acceleration command plus fixed weighted
   sums of the curvatures) instead of a loop -- and the stopping P controller (gain 0.5) when
   both the current and the reference speed are <= 0.2 m/s.
4. The bicycle model: first-order lags on acceleration (0.2 s) and steering (0.05 s), steering
   clipped to +-pi/3, Euler integration at 0.1 s; lateral velocity and acceleration are zero after the
   first state (as NAVSIM, so the comfort bound on lateral acceleration only sees the initial state).

State layout ``S = 11`` (NAVSIM's ``StateIndex``): x, y, heading, vx, vy, ax, ay, steering angle,
steering rate, yaw rate, yaw acceleration; velocities and accelerations in the body frame.

The one input NAVSIM reads that ``Sample`` lacks is the current steering angle: it is set to the
kinematic-bicycle angle of the current yaw rate, atan(wheelbase * yaw_rate / vx) (0 below 0.5 m/s),
so the simulation starts without a steering transient on curves.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax.metrics.geometry import EGO_WHEELBASE, wrap_angle
from dynvla_jax.world.config import SIM_DT, TRAJ_DT, TRAJ_LEN

# State layout (NAVSIM StateIndex).
X, Y, HEADING, VX, VY, AX, AY, STEER, STEER_RATE, YAW_RATE, YAW_ACCEL = range(11)
STATE_NAMES: tuple[str, ...] = ("x", "y", "heading", "vx", "vy", "ax", "ay", "steering_angle",
                                "steering_rate", "yaw_rate", "yaw_acceleration")
STATE_DIM = len(STATE_NAMES)
EGO_STATE_DIM = 5  # Sample.ego_state = (vx, vy, ax, ay, yaw_rate)

DT = SIM_DT  # s, simulation and scoring step (NAVSIM proposal sampling: 40 poses at 0.1 s)
NUM_STATES = int(round(TRAJ_LEN * TRAJ_DT / SIM_DT)) + 1  # 41: t .. t + 4 s

# Kinematic bicycle (NAVSIM BatchKinematicBicycleModel defaults).
MAX_STEERING = np.pi / 3.0
ACCEL_TIME_CONSTANT = 0.2  # s
STEERING_TIME_CONSTANT = 0.05  # s

# LQR tracker (NAVSIM BatchLQRTracker defaults).
Q_LONGITUDINAL = 10.0
R_LONGITUDINAL = 1.0
Q_LATERAL = (1.0, 10.0, 0.0)  # lateral error, heading error, steering angle
R_LATERAL = 1.0
TRACKING_HORIZON = 10  # steps
JERK_PENALTY = 1e-4
CURVATURE_RATE_PENALTY = 1e-2
STOPPING_GAIN = 0.5
STOPPING_VELOCITY = 0.2  # m/s
# The curvature fit's normal matrix is singular at standstill: nuPlan regularizes the initial curvature
# by 1e-10 in float64. In float32 a floor on every diagonal entry is needed; 1e-6 changes curvatures only
# where v^2 dt^2 < ~1e-4 (v < 0.1 m/s), where curvature has no effect on the motion.
CURVATURE_FLOOR = 1e-6
MIN_SPEED_FOR_STEERING = 0.5  # m/s, below it the initial steering angle is 0


@functools.lru_cache(maxsize=None)
def _speed_fit_matrix() -> np.ndarray:
  """Constant [M, M] map from projected displacements q_k = d_k . (cos h_k, sin h_k) to the fitted speed
  profile v (M = 40), equal to nuPlan's ``_fit_initial_velocity_and_acceleration_profile``.

  nuPlan solves min ||y - A x||^2 + lambda ||R x||^2 over x = (v0, a_0..a_{M-2}) with row pair k of A =
  u_k dt L_k (u_k the unit heading vector, L_k the row of v_k = v0 + dt * sum_{j<k} a_j). Since
  u_k . u_k = 1, A^T A = dt^2 L^T L and A^T y = dt L^T q: the solution is linear in q with a matrix
  independent of the headings.
  """
  m = NUM_STATES - 1
  lower = np.zeros((m, m))
  lower[:, 0] = 1.0
  for k in range(1, m):
    lower[k, 1:k + 1] = DT
  band = np.zeros((m - 2, m - 1))
  band[:, 1:] += np.eye(m - 2)
  band[:, :-1] -= np.eye(m - 2)
  reg = np.concatenate([np.zeros((m - 2, 1)), band], axis=1)
  normal = DT**2 * lower.T @ lower + JERK_PENALTY * reg.T @ reg
  return (lower @ np.linalg.solve(normal, DT * lower.T)).astype(np.float32)


@functools.lru_cache(maxsize=None)
def _interpolation_weights() -> tuple[np.ndarray, np.ndarray]:
  """Knot index [41] and weight [41] of the linear interpolation from 9 knots (0.5 s) to 41 states."""
  t = np.arange(NUM_STATES) * DT
  seg = np.minimum(np.floor(t / TRAJ_DT + 1e-9).astype(np.int32), TRAJ_LEN - 1)
  w = (t - seg * TRAJ_DT) / TRAJ_DT
  return seg, w.astype(np.float32)


def interpolate(trajectory: jax.Array) -> jax.Array:
  """The plan [8, 3] with the current pose prepended, sampled every 0.1 s: poses [41, 3]."""
  knots = jnp.concatenate([jnp.zeros((1, 3), trajectory.dtype), trajectory], axis=0)  # [9, 3]
  # Unwrap headings so interpolation takes the short way round (nuPlan's AngularInterpolator).
  dh = wrap_angle(jnp.diff(knots[:, 2]))
  heading = jnp.concatenate([knots[:1, 2], knots[0, 2] + jnp.cumsum(dh)])
  knots = jnp.concatenate([knots[:, :2], heading[:, None]], axis=1)
  seg, w = _interpolation_weights()
  poses = (1.0 - w[:, None]) * knots[seg] + w[:, None] * knots[seg + 1]
  return poses.at[:, 2].set(wrap_angle(poses[:, 2]))


def _thomas(lower: jax.Array, diag: jax.Array, upper: jax.Array, rhs: jax.Array) -> jax.Array:
  """Solve one tridiagonal system [n] (lower[0] and upper[-1] unused) by the Thomas algorithm."""

  def forward(carry, x):
    c_prev, d_prev = carry
    a, b, c, r = x
    m = b - a * c_prev
    c_new, d_new = c / m, (r - a * d_prev) / m
    return (c_new, d_new), (c_new, d_new)

  zero = jnp.zeros((), diag.dtype)
  _, (cp, dp) = jax.lax.scan(forward, (zero, zero), (lower, diag, upper, rhs))

  def backward(x_next, x):
    c, d = x
    xi = d - c * x_next
    return xi, xi

  _, sol = jax.lax.scan(backward, zero, (cp, dp), reverse=True)
  return sol


def reference_profiles(poses: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Fitted speed [40] and curvature [40] profiles of reference poses [41, 3] (nuPlan's
  ``get_velocity_curvature_profiles_with_derivatives_from_poses``)."""
  disp = jnp.diff(poses[:, :2], axis=0)  # [40, 2]
  h = poses[:-1, 2]
  q = disp[:, 0] * jnp.cos(h) + disp[:, 1] * jnp.sin(h)
  speed = jnp.asarray(_speed_fit_matrix()) @ q
  # Curvature: min sum_k (e_k - v_k dt kappa_k)^2 + lambda_c sum_k ((kappa_{k+1} - kappa_k) / dt)^2
  # (+ nuPlan's 1e-10 kappa_0^2): the normal equations in kappa are tridiagonal.
  e = wrap_angle(jnp.diff(poses[:, 2]))
  w = (speed * DT) ** 2
  mu = CURVATURE_RATE_PENALTY / DT**2
  n = speed.shape[0]
  dtd = jnp.full((n,), 2.0).at[0].set(1.0).at[-1].set(1.0)
  diag = w + mu * dtd + CURVATURE_FLOOR
  off = jnp.full((n,), -mu)
  curvature = _thomas(off, diag, off, e * speed * DT)
  return speed, curvature


def initial_state(ego_state: jax.Array) -> jax.Array:
  """State [S] at t from ``Sample.ego_state`` (vx, vy, ax, ay, yaw_rate): pose (0, 0, 0)."""
  vx, vy, ax, ay, yaw_rate = (ego_state[i] for i in range(EGO_STATE_DIM))
  moving = jnp.abs(vx) > MIN_SPEED_FOR_STEERING
  steer = jnp.where(moving, jnp.arctan(EGO_WHEELBASE * yaw_rate / jnp.where(moving, vx, 1.0)), 0.0)
  steer = jnp.clip(steer, -MAX_STEERING, MAX_STEERING)
  zero = jnp.zeros_like(vx)
  return jnp.stack([zero, zero, zero, vx, vy, ax, ay, steer, zero, yaw_rate, zero])


@functools.lru_cache(maxsize=None)
def _horizon_constants() -> tuple[np.ndarray, dict[str, float]]:
  """Constants of the closed-form lateral LQR over the tracking horizon (see ``_lateral_lqr``).

  Returns the curvature weights W [H, 5] (columns 1, j, n_j, j n_j + m_j, j m_j) and scalar sums, with
  j = 0 .. H-1, n_j = H-1-j (steps after j) and m_j = sum_{k>j} k.
  """
  h = TRACKING_HORIZON
  j = np.arange(h, dtype=np.float64)
  n = h - 1 - j
  m = np.array([j[k + 1:].sum() for k in range(h)])
  weights = np.stack([np.ones(h), j, n, j * n + m, j * m], axis=1)
  sums = {"j": j.sum(), "j2": (j * j).sum(), "n": n.sum(), "jn_m": (j * n + m).sum(), "jm": (j * m).sum(),
          "jn": (j * n).sum(), "jm_j2n": (j * m + j * j * n).sum(), "j2m": (j * j * m).sum()}
  return weights.astype(np.float32), {k: float(v) for k, v in sums.items()}


def _lateral_lqr(err0: jax.Array, v0: jax.Array, accel: jax.Array, curv_sums: jax.Array) -> jax.Array:
  """Steering-rate command of nuPlan's one-step lateral LQR, in closed form.

  nuPlan linearizes the error dynamics over the H = 10 step horizon, x = (e, psi, delta), input u (the
  steering rate), speeds v_j = v0 + accel dt j and reference curvatures kappa_j:
    delta_{j+1} = delta_j + dt u,  psi_{j+1} = psi_j + b_j delta_j + c_j,  e_{j+1} = e_j + a_j psi_j,
  a_j = v_j dt, b_j = v_j dt / wheelbase, c_j = -v_j kappa_j dt, multiplies the H step matrices into
  x_H = A x_0 + B u + g, and returns u = -(B^T Q B + R)^-1 B^T Q wrap(A x_0 + g). Unrolling the
  recursion, every entry of A x_0 + g and B is a polynomial in (v0, accel) with constant coefficients,
  plus five fixed weighted sums of the curvatures (``curv_sums`` = kappa @ W, computed for all steps
  before the loop), so each step is a handful of scalar operations.
  """
  _, c = _horizon_constants()
  e0, psi0, delta0 = err0[0], err0[1], err0[2]
  al = accel * DT
  h = TRACKING_HORIZON
  sum_v = h * v0 + al * c["j"]
  quad = lambda k0, k1, k2: v0 * v0 * k0 + v0 * al * k1 + al * al * k2
  e_free = (e0 + psi0 * DT * sum_v + delta0 * DT**2 / EGO_WHEELBASE * quad(c["n"], c["jn_m"], c["jm"])
            - DT**2 * quad(curv_sums[2], curv_sums[3], curv_sums[4]))
  psi_free = psi0 + delta0 * DT / EGO_WHEELBASE * sum_v - DT * (v0 * curv_sums[0] + al * curv_sums[1])
  g_e = DT**3 / EGO_WHEELBASE * quad(c["jn"], c["jm_j2n"], c["j2m"])
  g_psi = DT**2 / EGO_WHEELBASE * (v0 * c["j"] + al * c["j2"])
  g_delta = h * DT
  q_e, q_psi, q_delta = Q_LATERAL
  tail = q_e * g_e * e_free + q_psi * g_psi * wrap_angle(psi_free) + q_delta * g_delta * wrap_angle(delta0)
  return -tail / (q_e * g_e * g_e + q_psi * g_psi * g_psi + q_delta * g_delta * g_delta + R_LATERAL)


def _step(state: jax.Array, ref_pose: jax.Array, ref_speed: jax.Array, curv_sums: jax.Array) -> jax.Array:
  """One tracker + bicycle step (NAVSIM ``track_trajectory`` then ``propagate_state``)."""
  v0 = state[VX]
  # Tracking errors in the reference pose's frame.
  dx, dy = state[X] - ref_pose[0], state[Y] - ref_pose[1]
  lat_err = -dx * jnp.sin(ref_pose[2]) + dy * jnp.cos(ref_pose[2])
  head_err = wrap_angle(state[HEADING] - ref_pose[2])
  stop = (ref_speed <= STOPPING_VELOCITY) & (v0 <= STOPPING_VELOCITY)
  b_lon = TRACKING_HORIZON * DT
  accel_lqr = -b_lon * Q_LONGITUDINAL * (v0 - ref_speed) / (b_lon * Q_LONGITUDINAL * b_lon + R_LONGITUDINAL)
  accel_cmd = jnp.where(stop, -STOPPING_GAIN * (v0 - ref_speed), accel_lqr)
  rate_lqr = _lateral_lqr(jnp.stack([lat_err, head_err, state[STEER]]), v0, accel_cmd, curv_sums)
  rate_cmd = jnp.where(stop, 0.0, rate_lqr)
  # Actuator lags (BatchKinematicBicycleModel._update_commands).
  accel = state[AX] + DT / (DT + ACCEL_TIME_CONSTANT) * (accel_cmd - state[AX])
  ideal_steer = state[STEER] + DT * rate_cmd
  steer_rate = DT / (DT + STEERING_TIME_CONSTANT) * (ideal_steer - state[STEER]) / DT
  # Euler step from the old speed and steering angle.
  c, s = jnp.cos(state[HEADING]), jnp.sin(state[HEADING])
  x = state[X] + v0 * c * DT
  y = state[Y] + v0 * s * DT
  heading = wrap_angle(state[HEADING] + v0 * jnp.tan(state[STEER]) / EGO_WHEELBASE * DT)
  vx = v0 + accel * DT
  steer = jnp.clip(state[STEER] + steer_rate * DT, -MAX_STEERING, MAX_STEERING)
  yaw_rate = vx * jnp.tan(steer) / EGO_WHEELBASE
  yaw_accel = (yaw_rate - state[YAW_RATE]) / DT
  zero = jnp.zeros_like(vx)
  return jnp.stack([x, y, heading, vx, zero, accel, zero, steer, steer_rate, yaw_rate, yaw_accel])


def simulate_one(trajectory: jax.Array, ego_state: jax.Array) -> jax.Array:
  """Simulated states [41, S] of one plan [8, 3] from one ``ego_state`` [5] (no shape checks)."""
  poses = interpolate(trajectory)
  speed, curvature = reference_profiles(poses)
  n = speed.shape[0]  # 40 control steps, current index i = 0 .. 39
  idx = np.arange(n)
  ref_speed = speed[np.minimum(idx + TRACKING_HORIZON, n - 1)]
  ref_curv = curvature[np.minimum(idx[:, None] + np.arange(TRACKING_HORIZON)[None], n - 1)]  # [40, 10]
  curv_sums = ref_curv @ jnp.asarray(_horizon_constants()[0])  # [40, 5]
  state0 = initial_state(ego_state)

  def body(state, xs):
    new = _step(state, *xs)
    return new, new

  _, states = jax.lax.scan(body, state0, (poses[:-1], ref_speed, curv_sums))
  return jnp.concatenate([state0[None], states], axis=0)


_simulate_flat = jax.jit(jax.vmap(simulate_one))


def check_shape(name: str, x, expected: tuple[int | None, ...], batch: tuple[int, ...] | None = None
                ) -> tuple[int, ...]:
  """Raise ValueError unless ``x`` has shape [*batch, *expected] (None matches any size); returns batch."""
  shape = tuple(np.shape(x))
  k = len(expected)
  ok = len(shape) >= k and all(e is None or s == e for s, e in zip(shape[len(shape) - k:], expected))
  got_batch = shape[:len(shape) - k] if len(shape) >= k else None
  if ok and batch is not None:
    ok = got_batch == tuple(batch)
  if not ok:
    lead = "..." if batch is None else ", ".join(map(str, batch))
    dims = ", ".join("*" if e is None else str(e) for e in expected)
    raise ValueError(f"{name}: expected shape [{lead + ', ' if lead else ''}{dims}], got {list(shape)}")
  return got_batch


def simulate(trajectory: jax.Array, ego_state: jax.Array) -> jax.Array:
  """Track plans with NAVSIM's LQR + kinematic bicycle.

  Args:
    trajectory: [..., 8, 3] planned rear-axle poses (x, y, heading) at 0.5 .. 4.0 s, ego frame at t.
    ego_state: [..., 5] (vx, vy, ax, ay, yaw_rate) at t, same leading shape.

  Returns:
    [..., 41, 11] simulated states at 0.0 .. 4.0 s (layout ``STATE_NAMES``). Non-finite plans are not
    sanitized here (``pdm.pdm_score`` does that).
  """
  batch = check_shape("trajectory", trajectory, (TRAJ_LEN, 3))
  check_shape("ego_state", ego_state, (EGO_STATE_DIM,), batch)
  traj = jnp.asarray(trajectory, jnp.float32).reshape((-1, TRAJ_LEN, 3))
  ego = jnp.asarray(ego_state, jnp.float32).reshape((-1, EGO_STATE_DIM))
  return _simulate_flat(traj, ego).reshape(batch + (NUM_STATES, STATE_DIM))
