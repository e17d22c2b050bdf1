"""Oriented 2-D boxes: corners and separating-axis overlap tests, vectorized over any batch shape.

A box is (x, y, heading, length, width) about its centre, as in ``Scene.agent_box``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_SIGNS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]], np.float32)  # front-left, ccw


def corners(box: jax.Array) -> jax.Array:
  """[..., 4, 2] corners of boxes [..., 5], counter-clockwise from front-left."""
  c, s = jnp.cos(box[..., 2]), jnp.sin(box[..., 2])
  hl, hw = 0.5 * box[..., 3], 0.5 * box[..., 4]
  lx = _SIGNS[:, 0] * hl[..., None]
  ly = _SIGNS[:, 1] * hw[..., None]
  x = box[..., 0, None] + c[..., None] * lx - s[..., None] * ly
  y = box[..., 1, None] + s[..., None] * lx + c[..., None] * ly
  return jnp.stack([x, y], axis=-1)


def _axes(box: jax.Array) -> tuple[jax.Array, jax.Array]:
  c, s = jnp.cos(box[..., 2]), jnp.sin(box[..., 2])
  return jnp.stack([c, s], -1), jnp.stack([-s, c], -1)


def overlap(a: jax.Array, b: jax.Array) -> jax.Array:
  """Whether boxes ``a`` [..., 5] and ``b`` [..., 5] (broadcasting) intersect (separating axes).

  Corners and axes are computed on the unbroadcast inputs, so testing [N, 1, 5] against [1, M, 5]
  costs N + M trigonometric evaluations, not N * M.
  """
  ca, cb = corners(a), corners(b)  # [..., 4, 2]
  sep = None
  for ax in (*_axes(a), *_axes(b)):  # [..., 2] each, from either box
    proj_a = ca[..., 0] * ax[..., None, 0] + ca[..., 1] * ax[..., None, 1]  # [..., 4]
    proj_b = cb[..., 0] * ax[..., None, 0] + cb[..., 1] * ax[..., None, 1]
    gap = (jnp.max(proj_a, -1) < jnp.min(proj_b, -1)) | (jnp.max(proj_b, -1) < jnp.min(proj_a, -1))
    sep = gap if sep is None else sep | gap
  return ~sep


def from_rear_axle(pose: jax.Array, length: float, width: float, rear_to_center: float) -> jax.Array:
  """Box [..., 5] of a vehicle whose rear-axle pose is ``pose`` [..., 3]."""
  x = pose[..., 0] + rear_to_center * jnp.cos(pose[..., 2])
  y = pose[..., 1] + rear_to_center * jnp.sin(pose[..., 2])
  shape = pose.shape[:-1]
  return jnp.stack([x, y, pose[..., 2], jnp.full(shape, length), jnp.full(shape, width)], axis=-1)


def transform_boxes(box: jax.Array, origin: jax.Array) -> jax.Array:
  """Boxes [..., 5] expressed in the frame of ``origin`` = (x, y, heading)."""
  c, s = jnp.cos(origin[2]), jnp.sin(origin[2])
  dx, dy = box[..., 0] - origin[0], box[..., 1] - origin[1]
  h = jnp.arctan2(jnp.sin(box[..., 2] - origin[2]), jnp.cos(box[..., 2] - origin[2]))
  return jnp.stack([c * dx + s * dy, -s * dx + c * dy, h, box[..., 3], box[..., 4]], axis=-1)

