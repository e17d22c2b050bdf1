"""Oriented-box geometry against independent numpy / matplotlib computations."""

from __future__ import annotations

import jax
from matplotlib.path import Path
import numpy as np

from dynvla_jax.metrics import geometry

# Jitted once each: eager mode would compile every primitive separately.
box_corners = jax.jit(geometry.box_corners)
boxes_intersect = jax.jit(geometry.boxes_intersect)
segment_intersects_box = jax.jit(geometry.segment_intersects_box)
project_on_polyline = jax.jit(geometry.project_on_polyline)
heading_to_point = jax.jit(geometry.heading_to_point)


def _random_boxes(rng, n):
  return np.stack([rng.uniform(-4, 4, n), rng.uniform(-4, 4, n), rng.uniform(-np.pi, np.pi, n),
                   rng.uniform(0.3, 6, n), rng.uniform(0.3, 3, n)], -1).astype(np.float32)


def _seg_cross(p, q, r, s):
  """Closed intersection of segments pq and rs (numpy, float64)."""
  def orient(a, b, c):
    return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
  return orient(r, s, p) * orient(r, s, q) <= 0 and orient(p, q, r) * orient(p, q, s) <= 0


def _polygons_intersect(a, b):
  """Convex polygons [4, 2] intersect iff an edge pair crosses or one holds a vertex of the other."""
  for i in range(4):
    for j in range(4):
      if _seg_cross(a[i], a[(i + 1) % 4], b[j], b[(j + 1) % 4]):
        return True
  return Path(a).contains_point(b[0]) or Path(b).contains_point(a[0])


def test_box_corners_order_and_extent():
  box = np.array([1.0, 2.0, np.pi / 2, 4.0, 2.0], np.float32)
  corners = np.asarray(box_corners(box))
  np.testing.assert_allclose(corners, [[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]], atol=1e-6)
  ego = np.asarray(box_corners(geometry.ego_box(np.zeros(3, np.float32))))
  np.testing.assert_allclose(ego[geometry.FRONT_LEFT], [geometry.EGO_FRONT_LENGTH, geometry.EGO_HALF_WIDTH],
                             atol=1e-6)
  np.testing.assert_allclose(ego[geometry.REAR_RIGHT], [-geometry.EGO_REAR_LENGTH, -geometry.EGO_HALF_WIDTH],
                             atol=1e-6)
  assert geometry.EGO_FRONT_LENGTH + geometry.EGO_REAR_LENGTH == geometry.EGO_LENGTH


def test_boxes_intersect_matches_polygon_test():
  rng = np.random.default_rng(0)
  a, b = _random_boxes(rng, 1500), _random_boxes(rng, 1500)
  got = np.asarray(boxes_intersect(a, b))
  ca, cb = np.asarray(box_corners(a), np.float64), np.asarray(box_corners(b), np.float64)
  want = np.array([_polygons_intersect(x, y) for x, y in zip(ca, cb)])
  assert 0.15 < want.mean() < 0.85  # both outcomes well represented
  np.testing.assert_array_equal(got, want)
  np.testing.assert_array_equal(got, np.asarray(boxes_intersect(b, a)))


def test_touching_boxes_intersect():
  a = np.array([0.0, 0.0, 0.0, 2.0, 2.0], np.float32)
  assert bool(boxes_intersect(a, np.array([2.0, 0.0, 0.0, 2.0, 2.0], np.float32)))
  assert not bool(boxes_intersect(a, np.array([2.01, 0.0, 0.0, 2.0, 2.0], np.float32)))


def test_segment_intersects_box_matches_polygon_test():
  rng = np.random.default_rng(1)
  boxes = _random_boxes(rng, 1500)
  p, q = rng.uniform(-5, 5, (1500, 2)).astype(np.float32), rng.uniform(-5, 5, (1500, 2)).astype(np.float32)
  got = np.asarray(segment_intersects_box(p, q, boxes))
  corners = np.asarray(box_corners(boxes), np.float64)
  want = np.array([any(_seg_cross(pp, qq, c[j], c[(j + 1) % 4]) for j in range(4))
                   or Path(c).contains_point(pp)
                   for pp, qq, c in zip(p.astype(np.float64), q.astype(np.float64), corners)])
  assert 0.15 < want.mean() < 0.85
  np.testing.assert_array_equal(got, want)


def test_project_on_polyline_matches_dense_sampling():
  rng = np.random.default_rng(2)
  t = np.linspace(0, 3, 40)
  line = np.stack([20 * t, 5 * np.sin(t)], -1).astype(np.float32)
  pts = rng.uniform([-5, -8], [65, 8], (100, 2)).astype(np.float32)
  got = np.asarray(project_on_polyline(pts, line))
  seg = np.diff(line.astype(np.float64), axis=0)
  cum = np.concatenate([[0], np.cumsum(np.linalg.norm(seg, axis=1))])
  u = np.linspace(0, 1, 801)[:-1]
  dense = (line[:-1, None] + u[None, :, None] * seg[:, None]).reshape(-1, 2)
  arc = (cum[:-1, None] + u[None] * np.linalg.norm(seg, axis=1)[:, None]).reshape(-1)
  dense, arc = np.concatenate([dense, line[-1:]]), np.concatenate([arc, cum[-1:]])
  nearest = np.argmin(((pts[:, None] - dense[None]) ** 2).sum(-1), axis=1)
  np.testing.assert_allclose(got, arc[nearest], atol=0.05)


def test_heading_to_point():
  pose = np.array([1.0, 1.0, np.pi / 2], np.float32)
  pts = np.array([[1.0, 5.0], [1.0, -3.0], [5.0, 1.0]], np.float32)
  np.testing.assert_allclose(np.asarray(heading_to_point(pose, pts)), [0.0, np.pi, np.pi / 2], atol=1e-6)
