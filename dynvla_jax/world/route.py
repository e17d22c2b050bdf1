"""The ego's route: a dense centerline polyline built by integrating a curvature profile.

A route is a straight lead-in, then either a constant-curvature section (a lane of a curved road) or a
90-degree turn whose curvature rises and falls smoothly (a sin^2 profile). A smooth profile keeps the
expert's yaw acceleration within NAVSIM's comfort bounds; a circular arc would step the curvature.

For a symmetric curvature profile that turns by 90 degrees, the curve is mirror-symmetric about the
bisector of its entry and exit directions, so it displaces the car equally along and across its entry
heading: ``TURN_SHAPE * L`` each, for a turn of arc length L. A turn is therefore specified by its
"effective radius" R (the displacement of the equivalent circular arc), and L = R / TURN_SHAPE.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax.world import roads

ROUTE_DU = 1.0  # m between dense route points
ROUTE_DENSE = 256  # dense route points (256 m)


def _turn_shape() -> float:
  tau = (np.arange(100000) + 0.5) / 100000
  phi = 0.5 * np.pi * (tau - np.sin(2 * np.pi * tau) / (2 * np.pi))
  return float(np.mean(np.cos(phi)))


TURN_SHAPE = _turn_shape()  # ~0.60: displacement per unit arc length of the sin^2 90-degree turn


def build(start: jax.Array, lead: jax.Array, curvature: jax.Array, turn: jax.Array, radius: jax.Array
          ) -> jax.Array:
  """Dense route poses [ROUTE_DENSE, 3] (x, y, heading).

  Args:
    start: (x, y, heading) of the route's first point.
    lead: metres of straight line before the turn (turn routes only).
    curvature: constant curvature of a non-turn route (0 for straight).
    turn: 0 no turn, +1 left, -1 right.
    radius: effective radius of the turn (see module docstring).
  """
  u = jnp.arange(ROUTE_DENSE, dtype=jnp.float32) * ROUTE_DU
  length = radius / TURN_SHAPE
  tau = jnp.clip((u + 0.5 * ROUTE_DU - lead) / length, 0.0, 1.0)  # segment midpoints
  kappa_turn = turn * (jnp.pi / length) * jnp.sin(jnp.pi * tau) ** 2  # integrates to turn * pi / 2
  kappa = jnp.where(turn == 0, curvature, kappa_turn)
  # Midpoint integration of heading and position along u.
  dphi = kappa * ROUTE_DU
  heading = start[2] + jnp.concatenate([jnp.zeros(1), jnp.cumsum(dphi[:-1])])
  mid = heading + 0.5 * dphi
  dx = jnp.cos(mid) * ROUTE_DU
  dy = jnp.sin(mid) * ROUTE_DU
  x = start[0] + jnp.concatenate([jnp.zeros(1), jnp.cumsum(dx[:-1])])
  y = start[1] + jnp.concatenate([jnp.zeros(1), jnp.cumsum(dy[:-1])])
  return jnp.stack([x, y, roads.wrap_angle(heading)], axis=-1)


def curvature_at(route: jax.Array, u: jax.Array) -> jax.Array:
  """Curvature of a dense route at arc length u (finite differences of heading)."""
  dh = roads.wrap_angle(jnp.diff(route[:, 2])) / ROUTE_DU
  dh = jnp.concatenate([dh, dh[-1:]])
  return jnp.interp(u, jnp.arange(route.shape[0]) * ROUTE_DU, dh)


def pose_at(route: jax.Array, u: jax.Array, offset: jax.Array | float = 0.0) -> jax.Array:
  """(x, y, heading) at arc length u, shifted left by ``offset`` metres (broadcasts)."""
  n = route.shape[0]
  f = jnp.clip(u / ROUTE_DU, 0.0, n - 1.0)
  i = jnp.clip(jnp.floor(f).astype(jnp.int32), 0, n - 2)
  a = f - i
  p0, p1 = route[i], route[i + 1]
  extra = jnp.maximum(u - (n - 1) * ROUTE_DU, 0.0)  # continue straight past the end
  x = p0[..., 0] * (1 - a) + p1[..., 0] * a
  y = p0[..., 1] * (1 - a) + p1[..., 1] * a
  h = p0[..., 2] + roads.wrap_angle(p1[..., 2] - p0[..., 2]) * a
  x = x + extra * jnp.cos(h) - offset * jnp.sin(h)
  y = y + extra * jnp.sin(h) + offset * jnp.cos(h)
  return jnp.stack([x, y, roads.wrap_angle(h)], axis=-1)


def project(route: jax.Array, points: jax.Array, coarse: int = 8) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Arc length u, signed lateral offset d (left positive) and route heading at the projection of
  ``points`` [..., 2] onto the polyline ``route`` [N, 3].

  Two-level search: the nearest of every ``coarse``-th vertex first, then the dense segments within
  ``coarse`` vertices of it (routes never come back near themselves within that distance).
  """
  n = route.shape[0]
  anchors = route[::coarse, :2]
  d2 = jnp.sum((points[..., None, :] - anchors) ** 2, -1)
  centre = jnp.argmin(d2, axis=-1) * coarse
  window = jnp.arange(-coarse, coarse)
  seg_i = jnp.clip(centre[..., None] + window, 0, n - 2)  # [..., 2 * coarse] segment indices
  a = route[seg_i, :2]
  seg = route[seg_i + 1, :2] - a
  seg_len2 = jnp.maximum(jnp.sum(seg * seg, -1), 1e-9)
  rel = points[..., None, :] - a
  t = jnp.clip(jnp.sum(rel * seg, -1) / seg_len2, 0.0, 1.0)
  closest = a + t[..., None] * seg
  dist2 = jnp.sum((points[..., None, :] - closest) ** 2, -1)
  j = jnp.argmin(dist2, axis=-1)
  pick = lambda x: jnp.take_along_axis(x, j[..., None], axis=-1)[..., 0]  # noqa: E731
  pick2 = lambda x: jnp.take_along_axis(x, j[..., None, None], axis=-2)[..., 0, :]  # noqa: E731
  seg_j, rel_j, t_j, i_j = pick2(seg), pick2(rel), pick(t), pick(seg_i)
  u = (i_j.astype(jnp.float32) + t_j) * ROUTE_DU
  cross = seg_j[..., 0] * rel_j[..., 1] - seg_j[..., 1] * rel_j[..., 0]
  d = jnp.sign(cross) * jnp.sqrt(pick(dist2))
  heading = jnp.arctan2(seg_j[..., 1], seg_j[..., 0])
  return u, d, heading
