"""Synthetic ego trajectories from a kinematic model, for FAST unit tests and for the representation study.

DynVLA (seeds/000_4e724676378177d8.txt, Sec. 3.2) tokenizes the ego plan with FAST (Pertsch et al. 2025).
The world dataset (``dynvla_jax.world.dataset``) is the real source of training trajectories; this
module is a dependency-free stand-in with the same format and a deliberately wide spread of
behaviours (cruising, braking to a stop, starting from rest, standing still, junction turns, lane
changes, curved roads), so the tokenizer can be developed and tested without generating images.

Every trajectory is float32 [8, 3]: poses (x, y, heading) at t + 0.5 .. t + 4.0 s in the ego frame at
t (x forward, y left, heading counter-clockwise, rear-axle reference), as in ``world/schema.py``.
"""

from __future__ import annotations

import numpy as np

_DT = 0.1  # s; integrate at the world's 10 Hz so the sampled poses look like the expert's
_STEPS = 40  # 4 s
_EVERY = 5  # one pose every 0.5 s
BEHAVIOURS: tuple[str, ...] = ("cruise", "brake", "start", "still", "turn", "lane_change", "curve")


def _bump(t: np.ndarray, centre: np.ndarray, width: np.ndarray) -> np.ndarray:
  """Raised cosine of unit height, ``width`` s wide: a smooth curvature or jerk profile."""
  u = (t[None, :] - centre[:, None]) / width[:, None]
  return np.where(np.abs(u) < 0.5, 0.5 * (1.0 + np.cos(2.0 * np.pi * u)), 0.0)


def trajectories(num: int, seed: int = 0) -> np.ndarray:
  """Smooth kinematic ego trajectories.

  Args:
    num: how many trajectories; behaviour ``i % len(BEHAVIOURS)`` for the i-th, so every batch of
      seven or more holds stops and turns.
    seed: numpy seed; the same (num, seed) gives the same array.

  Returns:
    float32 [num, 8, 3] poses (x, y, heading) at t + 0.5 .. t + 4.0 s in the ego frame at t.
  """
  rng = np.random.default_rng(seed)
  kind = np.arange(num) % len(BEHAVIOURS)
  t = np.arange(_STEPS) * _DT
  u = lambda lo, hi: rng.uniform(lo, hi, num)  # noqa: E731
  v0, accel = u(2.0, 20.0), u(-1.0, 1.0)
  kappa_road = rng.normal(0.0, 0.001, num)
  kappa_bump = np.zeros(num)
  centre, width = u(1.0, 3.0), u(1.5, 3.5)
  lane_change = np.zeros(num)
  # Braking: a hard constant deceleration; the speed is clipped at zero below, so most of these stop.
  brake = kind == 1
  v0 = np.where(brake, u(3.0, 15.0), v0)
  accel = np.where(brake, -u(2.0, 7.0), accel)
  # Starting from rest, possibly after a short wait (``start_at``).
  start = kind == 2
  v0 = np.where(start, u(0.0, 1.0), v0)
  accel = np.where(start, u(0.5, 3.0), accel)
  start_at = np.where(start, u(0.0, 1.5), 0.0)
  still = kind == 3
  v0 = np.where(still, 0.0, v0)
  accel = np.where(still, 0.0, accel)
  # Junction turn: slow, with a curvature bump whose integral over the path turns the car by up to
  # ~pi/2 (heading within +-pi/2, as the world's turns).
  turn = kind == 4
  v0 = np.where(turn, u(3.0, 8.0), v0)
  accel = np.where(turn, u(-0.3, 0.3), accel)
  width = np.where(turn, u(2.5, 4.0), width)
  # The bump integrates to width / 2 s, so at speed ~v0 this turns by the drawn angle.
  turn_angle = rng.choice([-1.0, 1.0], num) * u(0.6, 1.5)
  kappa_bump = np.where(turn, turn_angle / (np.maximum(v0, 0.1) * width / 2.0), kappa_bump)
  # Lane change: an S-shaped curvature (derivative of a bump) moving the car ~one lane sideways.
  lc = kind == 5
  v0 = np.where(lc, u(6.0, 16.0), v0)
  accel = np.where(lc, u(-0.3, 0.3), accel)
  # One period of sine curvature over a path of length L shifts the car sideways by ~amp L^2 / pi
  # (measured: 2.5-4 m, about one lane).
  path = np.maximum(v0, 0.1) * 2.0
  lane_change = np.where(lc, rng.choice([-1.0, 1.0], num) * u(2.5, 4.0) * np.pi / path**2, 0.0)
  # Curved road: constant curvature up to 1 / 150 m.
  curve = kind == 6
  kappa_road = np.where(curve, rng.uniform(-1.0 / 150.0, 1.0 / 150.0, num), kappa_road)

  a = np.where(t[None, :] >= start_at[:, None], accel[:, None], 0.0)
  kappa = kappa_road[:, None] + kappa_bump[:, None] * _bump(t, centre, width)
  kappa = kappa + lane_change[:, None] * np.sin(2.0 * np.pi * (t[None, :] - centre[:, None] + 1.0) / 2.0) * (
      _bump(t, centre, np.full(num, 2.0)) > 0)
  x = np.zeros(num)
  y = np.zeros(num)
  th = np.zeros(num)
  v = v0.copy()
  out = np.zeros((num, _STEPS // _EVERY, 3))
  for k in range(_STEPS):
    # Semi-implicit Euler at 10 Hz on the rear axle: heading rate = v * curvature.
    v = np.maximum(v + a[:, k] * _DT, 0.0)
    th = th + v * kappa[:, k] * _DT
    x = x + v * np.cos(th) * _DT
    y = y + v * np.sin(th) * _DT
    if (k + 1) % _EVERY == 0:
      out[:, (k + 1) // _EVERY - 1] = np.stack([x, y, th], axis=-1)
  return out.astype(np.float32)
