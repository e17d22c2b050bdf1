"""NAVSIM's comfort sub-score: six bounds on Savitzky-Golay-smoothed motion signals of the simulated ego.

Part of the PDM Score that DynVLA (seeds/000_4e724676378177d8.txt) reports and optimizes. NAVSIM v1
(``pdm_comfort_metrics.py``) calls ``scipy.signal.savgol_filter`` (mode ``interp``) with these windows
over the 41 states at 0.1 s; each call is a fixed linear map of the signal, so it is precomputed here
once as a 41 x 41 matrix and applied with a matmul (batched, jit-friendly):

| signal                       | smoothing / derivative                           | bound          |
| ---------------------------- | ------------------------------------------------ | -------------- |
| longitudinal acceleration    | window 41, order 2                               | (-4.05, 2.40)  |
| lateral acceleration         | window 41, order 2                               | abs < 4.89     |
| jerk (of hypot(ax, ay))      | window 8, order 2, then d/dt window 41, order 2  | abs < 8.37     |
| longitudinal jerk (of ax)    | window 8, order 2, then d/dt window 41, order 2  | abs < 4.13     |
| yaw rate (unwrapped heading) | d/dt, window 5, order 2                          | abs < 0.95     |
| yaw acceleration             | d2/dt2, window 5, order 3                        | abs < 1.93     |

The windows are NAVSIM's effective ones, quirks included: the acceleration bounds pass
``window_length=n_time`` (a global quadratic fit); the jerk smooths the acceleration with the default
window 8 before differentiating over n_time; the yaw metrics drop their ``window_length`` argument, so
the default 5 of ``_approximate_derivatives`` applies. Bounds are strict, as ``_within_bound``.
NAVSIM's rounding to 8 decimals is omitted (below float32 resolution).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax.metrics import tracking

MIN_LON_ACCEL, MAX_LON_ACCEL = -4.05, 2.40  # m/s^2
MAX_ABS_LAT_ACCEL = 4.89  # m/s^2
MAX_ABS_JERK = 8.37  # m/s^3
MAX_ABS_LON_JERK = 4.13  # m/s^3
MAX_ABS_YAW_RATE = 0.95  # rad/s
MAX_ABS_YAW_ACCEL = 1.93  # rad/s^2

COMFORT_NAMES: tuple[str, ...] = ("lon_acceleration", "lat_acceleration", "jerk", "lon_jerk",
                                  "yaw_acceleration", "yaw_rate")  # NAVSIM's order


def _poly_derivative_weights(positions: np.ndarray, order: int, deriv: int, at: np.ndarray) -> np.ndarray:
  """Weights [len(at), len(positions)] mapping samples at ``positions`` to the ``deriv``-th derivative,
  evaluated at ``at``, of their least-squares polynomial of degree ``order``."""
  vander = positions[:, None] ** np.arange(order + 1)[None]  # [w, order + 1]
  fit = np.linalg.pinv(vander)  # polynomial coefficients = fit @ samples
  powers = np.arange(order + 1)
  coef = np.array([math.factorial(p) / math.factorial(p - deriv) if p >= deriv else 0.0 for p in powers])
  expo = np.maximum(powers - deriv, 0)
  basis = coef[None] * at[:, None] ** expo[None]  # d^deriv/dx^deriv of x^p at ``at``
  return basis @ fit


@functools.lru_cache(maxsize=None)
def savgol_matrix(n: int, window: int, order: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
  """[n, n] matrix M with M @ x == scipy.signal.savgol_filter(x, window, order, deriv, delta) (mode
  ``interp``), built from the least-squares definition (no scipy).

  Interior outputs convolve the window's centred weights; scipy centres an even window half a sample
  to the right (its kernel origin shifts), so output i reads samples i - h + 1 .. i + h for window 2h,
  weighted for positions -(h - 1/2) .. h - 1/2. The first and last ``window // 2`` outputs come from
  the polynomial fitted to the first / last ``window`` samples.
  """
  if not (order < window <= n):
    raise ValueError(f"savgol_matrix: expected order < window <= n, got order={order} window={window} n={n}")
  half = window // 2
  m = np.zeros((n, n))
  if window % 2:
    pos = np.arange(window) - half
    first = -half  # sample offset of weight 0
  else:
    pos = np.arange(window) - (half - 0.5)
    first = -half + 1
  centre = _poly_derivative_weights(pos.astype(np.float64), order, deriv, np.zeros(1))[0]
  for i in range(half, n - half):
    m[i, i + first:i + first + window] = centre
  edge = np.arange(window, dtype=np.float64)
  left = _poly_derivative_weights(edge, order, deriv, np.arange(half, dtype=np.float64))
  m[:half, :window] = left
  right = _poly_derivative_weights(edge, order, deriv, np.arange(window - half, window, dtype=np.float64))
  m[n - half:, n - window:] = right
  return m / delta**deriv


def unwrap(heading: jax.Array) -> jax.Array:
  """NAVSIM's ``_phase_unwrap`` along the last axis."""
  steps = jnp.round(jnp.diff(heading, axis=-1) / (2.0 * jnp.pi))
  adjust = jnp.concatenate([jnp.zeros_like(heading[..., :1]), jnp.cumsum(steps, axis=-1)], axis=-1)
  return heading - 2.0 * jnp.pi * adjust


def comfort_signals(states: jax.Array) -> dict[str, jax.Array]:
  """The six smoothed signals [..., 41] of simulated states [..., 41, S] (``COMFORT_NAMES``)."""
  n = states.shape[-2]
  dt = tracking.DT
  m = lambda *a: jnp.asarray(savgol_matrix(n, *a), states.dtype)
  apply = lambda mat, x: jnp.einsum("ij,...j->...i", mat, x)
  ax, ay = states[..., tracking.AX], states[..., tracking.AY]
  smooth_n, smooth_8 = m(n, 2), m(min(8, n), 2)
  d1_n = m(n, 2, 1, dt)
  heading = unwrap(states[..., tracking.HEADING])
  return {
      "lon_acceleration": apply(smooth_n, ax),
      "lat_acceleration": apply(smooth_n, ay),
      "jerk": apply(d1_n, apply(smooth_8, jnp.hypot(ax, ay))),
      "lon_jerk": apply(d1_n, apply(smooth_8, ax)),
      "yaw_acceleration": apply(m(min(5, n), 3, 2, dt), heading),
      "yaw_rate": apply(m(min(5, n), 2, 1, dt), heading),
  }


def comfort_checks(states: jax.Array) -> jax.Array:
  """[..., 6] bool: each of NAVSIM's six bounds holds at every state (order ``COMFORT_NAMES``)."""
  sig = comfort_signals(states)
  within = lambda x, lo, hi: jnp.all((x > lo) & (x < hi), axis=-1)
  return jnp.stack([
      within(sig["lon_acceleration"], MIN_LON_ACCEL, MAX_LON_ACCEL),
      within(sig["lat_acceleration"], -MAX_ABS_LAT_ACCEL, MAX_ABS_LAT_ACCEL),
      within(sig["jerk"], -MAX_ABS_JERK, MAX_ABS_JERK),
      within(sig["lon_jerk"], -MAX_ABS_LON_JERK, MAX_ABS_LON_JERK),
      within(sig["yaw_acceleration"], -MAX_ABS_YAW_ACCEL, MAX_ABS_YAW_ACCEL),
      within(sig["yaw_rate"], -MAX_ABS_YAW_RATE, MAX_ABS_YAW_RATE),
  ], axis=-1)


def comfort(states: jax.Array) -> jax.Array:
  """NAVSIM's comfort sub-score [...] in {0, 1} of simulated states [..., 41, S]."""
  return jnp.all(comfort_checks(states), axis=-1).astype(states.dtype)
