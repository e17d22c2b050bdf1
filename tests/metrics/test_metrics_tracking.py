"""The JAX PDM simulation against a plain float64 numpy port of NAVSIM's PDMSimulator.

The port below follows NAVSIM v1's BatchLQRTracker / BatchKinematicBicycleModel loop by loop (explicit
pinv least squares, explicit 3 x 3 matrix products over the tracking horizon), so it checks the closed
forms the JAX code uses (constant speed-fit matrix, tridiagonal curvature fit, cumulative-sum LQR).
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from dynvla_jax.metrics import geometry, scenes, tracking

DT = 0.1
H = 10


def _wrap(a):
  return np.arctan2(np.sin(a), np.cos(a))


def _interpolate(plan):
  knots = np.concatenate([np.zeros((1, 3)), plan.astype(np.float64)])
  knots[:, 2] = np.unwrap(knots[:, 2])
  t_knots = np.arange(9) * 0.5
  t = np.arange(41) * DT
  out = np.stack([np.interp(t, t_knots, knots[:, i]) for i in range(3)], -1)
  out[:, 2] = _wrap(out[:, 2])
  return out


def _profiles(poses):
  disp = np.diff(poses[:, :2], axis=0)
  m = len(disp)
  y = disp.reshape(-1)
  heads = poses[:-1, 2]
  u = np.zeros(2 * m)
  u[0::2], u[1::2] = np.cos(heads), np.sin(heads)
  a = np.repeat(u[:, None] * DT**2, m, axis=1)
  a[:, 0] = u * DT
  mask = np.repeat(np.triu(np.ones((m, m), bool), k=1), 2, axis=0)
  a[mask] = 0.0
  band = np.zeros((m - 2, m - 1))
  band[:, 1:] += np.eye(m - 2)
  band[:, :-1] -= np.eye(m - 2)
  r = np.concatenate([np.zeros((m - 2, 1)), band], 1)
  x = np.linalg.pinv(a.T @ a + 1e-4 * r.T @ r) @ a.T @ y
  speed = x[0] + np.concatenate([[0.0], np.cumsum(x[1:] * DT)])
  e = _wrap(np.diff(poses[:, 2]))
  a = np.tri(m)
  a[:, 0] = speed * DT
  a[1:, 1:] *= (speed[1:] * DT**2)[:, None]
  q = 1e-2 * np.eye(m)
  q[0, 0] = 1e-10
  x = np.linalg.pinv(a.T @ a + q) @ a.T @ e
  curv = x[0] + np.concatenate([[0.0], np.cumsum(x[1:] * DT)])
  return speed, curv


def _navsim_simulate(plan, state0):
  poses = _interpolate(plan)
  speed, curv = _profiles(poses)
  n = len(speed)
  states = [state0.astype(np.float64)]
  for i in range(n):
    s = states[-1]
    ref_idx = min(i + H, n - 1)
    v_ref = speed[ref_idx]
    curvs = np.full(H, curv[ref_idx])
    curvs[:ref_idx - i] = curv[i:ref_idx]
    dx, dy = s[0] - poses[i, 0], s[1] - poses[i, 1]
    lat = -dx * np.sin(poses[i, 2]) + dy * np.cos(poses[i, 2])
    head = _wrap(s[2] - poses[i, 2])
    v0 = s[3]
    if v_ref <= 0.2 and v0 <= 0.2:
      accel_cmd, rate_cmd = -0.5 * (v0 - v_ref), 0.0
    else:
      accel_cmd = -1.0 / (1.0 * 10.0 * 1.0 + 1.0) * 1.0 * 10.0 * (v0 - v_ref)
      vs = v0 + accel_cmd * DT * np.arange(H)
      a_m, b_m, g = np.eye(3), np.zeros(3), np.zeros(3)
      for v, k in zip(vs, curvs):
        step = np.eye(3)
        step[0, 1] = v * DT
        step[1, 2] = v * DT / geometry.EGO_WHEELBASE
        aff = np.array([0.0, -v * k * DT, 0.0])
        a_m, b_m, g = step @ a_m, step @ b_m + np.array([0.0, 0.0, DT]), step @ g + aff
      err = a_m @ np.array([lat, head, s[7]]) + g
      err[1:] = _wrap(err[1:])
      qm = np.diag([1.0, 10.0, 0.0])
      rate_cmd = -(b_m @ qm @ err) / (b_m @ qm @ b_m + 1.0)
    accel = DT / (DT + 0.2) * (accel_cmd - s[5]) + s[5]
    steer_target = s[7] + DT * rate_cmd
    steer_upd = DT / (DT + 0.05) * (steer_target - s[7]) + s[7]
    steer_rate = (steer_upd - s[7]) / DT
    out = s.copy()
    out[0] = s[0] + v0 * np.cos(s[2]) * DT
    out[1] = s[1] + v0 * np.sin(s[2]) * DT
    out[2] = _wrap(s[2] + v0 * np.tan(s[7]) / geometry.EGO_WHEELBASE * DT)
    out[3] = v0 + accel * DT
    out[4] = 0.0
    out[7] = np.clip(s[7] + steer_rate * DT, -np.pi / 3, np.pi / 3)
    out[9] = out[3] * np.tan(out[7]) / geometry.EGO_WHEELBASE
    out[5], out[6] = accel, 0.0
    out[10] = (out[9] - s[9]) / DT
    out[8] = steer_rate
    states.append(out)
  return np.stack(states)


def _cases():
  rng = np.random.default_rng(3)
  plans, egos = [], []
  for _ in range(6):
    v = float(rng.uniform(0.0, 16.0))
    yaw = float(rng.uniform(-0.25, 0.25))
    plans.append(scenes.plan(v, accel=float(rng.uniform(-2.5, 1.5)), yaw_rate=yaw,
                             lateral_speed=float(rng.uniform(-0.6, 0.6))))
    egos.append(scenes.ego_state(v * float(rng.uniform(0.8, 1.2)), yaw_rate=yaw))
  plans.append(np.zeros((8, 3), np.float32))  # stand still from rest: the stopping controller
  egos.append(scenes.ego_state(0.0))
  plans.append(scenes.plan(0.0, accel=1.5))  # start from rest
  egos.append(scenes.ego_state(0.0))
  return np.stack(plans), np.stack(egos)


def test_simulate_matches_navsim_port():
  plans, egos = _cases()
  got = np.asarray(tracking.simulate(plans, egos))
  assert got.shape == (len(plans), 41, tracking.STATE_DIM)
  for plan, ego, states in zip(plans, egos, got):
    ref = _navsim_simulate(plan, np.asarray(tracking.initial_state(ego)))
    np.testing.assert_allclose(states[:, :2], ref[:, :2], atol=2e-3)
    np.testing.assert_allclose(_wrap(states[:, 2] - ref[:, 2]), 0.0, atol=2e-4)
    np.testing.assert_allclose(states[:, 3:], ref[:, 3:], atol=5e-3)


def test_interpolation_and_profiles():
  plans, _ = _cases()
  interp = jax.jit(jax.vmap(tracking.interpolate))
  profiles = jax.jit(jax.vmap(tracking.reference_profiles))
  all_poses = interp(plans)
  all_speed, all_curv = (np.asarray(x) for x in profiles(all_poses))
  for plan, poses, speed, curv in zip(plans, np.asarray(all_poses), all_speed, all_curv):
    np.testing.assert_allclose(poses[::5][1:], plan, atol=1e-5)
    np.testing.assert_allclose(poses, _interpolate(plan), atol=1e-4)
    ref_speed, ref_curv = _profiles(_interpolate(plan))
    np.testing.assert_allclose(speed, ref_speed, atol=2e-3)
    moving = ref_speed > 0.5
    np.testing.assert_allclose(curv[moving], ref_curv[moving], atol=2e-3)


def test_constant_speed_plan_is_tracked_exactly():
  states = np.asarray(tracking.simulate(scenes.plan(10.0), scenes.ego_state(10.0)))
  np.testing.assert_allclose(states[:, tracking.X], 10.0 * 0.1 * np.arange(41), atol=1e-3)
  np.testing.assert_allclose(states[:, [tracking.Y, tracking.HEADING, tracking.AX]], 0.0, atol=1e-4)


def test_wrong_shapes_raise():
  with pytest.raises(ValueError, match=r"trajectory: expected shape \[\.\.\., 8, 3\], got \[7, 3\]"):
    tracking.simulate(np.zeros((7, 3)), np.zeros(5))
  with pytest.raises(ValueError, match=r"ego_state: expected shape \[2, 5\], got \[3, 5\]"):
    tracking.simulate(np.zeros((2, 8, 3)), np.zeros((3, 5)))
