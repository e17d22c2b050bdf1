"""Ego footprint and oriented-box geometry for the PDM Score (NAVSIM v1), in vectorized JAX.

DynVLA (seeds/000_4e724676378177d8.txt, Sec. 4 and Appendix) is evaluated with NAVSIM's PDM Score and
fine-tuned with it as the GRPO reward. NAVSIM scores with shapely polygons, one scene at a time; here
every box is a 5-vector (cx, cy, heading, length, width) and the predicates NAVSIM needs -- box/box
"intersects", front-bumper segment/box "intersects", polyline projection -- are closed-form separating
axis tests, so a whole batch of trajectories is scored inside one compiled function.

Conventions (as nuPlan/NAVSIM): x forward, y left, heading counter-clockwise, ego poses refer to the
rear axle. Corners come in NAVSIM's ``BBCoordsIndex`` order: front-left, rear-left, rear-right,
front-right, so the front bumper is the segment corner 0 -> corner 3. Touching counts as intersecting
(shapely's ``intersects`` is closed), so every separation test below is strict.

The ego constants are nuPlan's ``get_pacifica_parameters()`` (``dynvla_jax.world.vehicle`` holds the
same numbers for the world; tests/metrics/test_metrics_world.py checks that they agree).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax.world.roads import wrap_angle

# nuPlan Chrysler Pacifica (get_pacifica_parameters), metres.
# The ego (nuPlan's Pacifica): one definition, shared with the world.
from dynvla_jax.world.vehicle import (EGO_FRONT_LENGTH, EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER,  # noqa: E402
                                      EGO_REAR_LENGTH, EGO_WHEELBASE, EGO_WIDTH)
EGO_HALF_LENGTH = EGO_LENGTH / 2.0
EGO_HALF_WIDTH = EGO_WIDTH / 2.0

# Corner order (NAVSIM BBCoordsIndex without CENTER).
FRONT_LEFT, REAR_LEFT, REAR_RIGHT, FRONT_RIGHT = range(4)

__all__ = [
    "EGO_LENGTH", "EGO_WIDTH", "EGO_FRONT_LENGTH", "EGO_REAR_LENGTH", "EGO_WHEELBASE",
    "EGO_REAR_AXLE_TO_CENTER", "EGO_HALF_LENGTH", "EGO_HALF_WIDTH", "FRONT_LEFT", "REAR_LEFT",
    "REAR_RIGHT", "FRONT_RIGHT", "wrap_angle", "ego_box", "box_corners", "frame_corners", "BoxFrame",
    "box_frame", "frames_intersect", "boxes_intersect", "segment_intersects_frame", "segment_intersects_box",
    "ahead_behind", "segments_intersect", "heading_to_point", "project_on_polyline",
]


def ego_box(pose: jax.Array) -> jax.Array:
  """The ego box [..., 5] = (cx, cy, heading, length, width) of rear-axle poses [..., 3]."""
  c, s = jnp.cos(pose[..., 2]), jnp.sin(pose[..., 2])
  cx = pose[..., 0] + EGO_REAR_AXLE_TO_CENTER * c
  cy = pose[..., 1] + EGO_REAR_AXLE_TO_CENTER * s
  return jnp.stack([cx, cy, pose[..., 2], jnp.full_like(cx, EGO_LENGTH), jnp.full_like(cx, EGO_WIDTH)], -1)


def box_corners(box: jax.Array) -> jax.Array:
  """Corners [..., 4, 2] of boxes [..., 5], in the order front-left, rear-left, rear-right, front-right."""
  return frame_corners(box_frame(box))


def frame_corners(box: "BoxFrame") -> jax.Array:
  """Corners [..., 4, 2] of a ``BoxFrame`` (same order as ``box_corners``)."""
  hl, hw = jnp.asarray(box.hl), jnp.asarray(box.hw)
  lon = jnp.stack(jnp.broadcast_arrays(hl, -hl, -hl, hl), -1)  # [..., 4]
  lat = jnp.stack(jnp.broadcast_arrays(hw, hw, -hw, -hw), -1)
  c, s = jnp.asarray(box.c)[..., None], jnp.asarray(box.s)[..., None]
  x = jnp.asarray(box.cx)[..., None] + c * lon - s * lat
  y = jnp.asarray(box.cy)[..., None] + s * lon + c * lat
  return jnp.stack([x, y], -1)


class BoxFrame(NamedTuple):
  """A box as centre, unit heading vector (c, s) and half extents; fields broadcast against each other.

  Splitting the trigonometry out lets callers compute it once per box and reuse it for every pair.
  """

  cx: jax.Array
  cy: jax.Array
  c: jax.Array
  s: jax.Array
  hl: jax.Array
  hw: jax.Array


def box_frame(box: jax.Array) -> BoxFrame:
  """``BoxFrame`` of boxes [..., 5]."""
  return BoxFrame(box[..., 0], box[..., 1], jnp.cos(box[..., 2]), jnp.sin(box[..., 2]), box[..., 3] / 2.0,
                  box[..., 4] / 2.0)


def frames_intersect(a: BoxFrame, b: BoxFrame) -> jax.Array:
  """Whether boxes ``a`` and ``b`` (broadcast) intersect, touching included.

  Separating axis theorem for two rectangles: they are disjoint iff one of the four edge normals
  separates them, i.e. the centre distance projected on that axis exceeds the sum of the two
  half-extents projected on it. With the relative rotation each pair costs ~40 flops, no trigonometry.
  """
  dx, dy = b.cx - a.cx, b.cy - a.cy
  cos_d = jnp.abs(a.c * b.c + a.s * b.s)  # |u_a . u_b| = |v_a . v_b|
  sin_d = jnp.abs(a.c * b.s - a.s * b.c)  # |u_a . v_b| = |v_a . u_b|
  sep_ua = jnp.abs(dx * a.c + dy * a.s) > a.hl + b.hl * cos_d + b.hw * sin_d
  sep_va = jnp.abs(-dx * a.s + dy * a.c) > a.hw + b.hl * sin_d + b.hw * cos_d
  sep_ub = jnp.abs(dx * b.c + dy * b.s) > b.hl + a.hl * cos_d + a.hw * sin_d
  sep_vb = jnp.abs(-dx * b.s + dy * b.c) > b.hw + a.hl * sin_d + a.hw * cos_d
  return ~(sep_ua | sep_va | sep_ub | sep_vb)


def boxes_intersect(a: jax.Array, b: jax.Array) -> jax.Array:
  """Whether oriented boxes ``a`` and ``b`` [..., 5] (broadcast) intersect, touching included."""
  return frames_intersect(box_frame(a), box_frame(b))


def segment_intersects_frame(p: jax.Array, q: jax.Array, box: BoxFrame) -> jax.Array:
  """Whether segments p -> q ([..., 2]) intersect boxes (broadcast), touching included.

  SAT with the box's two axes and the segment's normal (a segment is a degenerate convex polygon).
  """
  c, s, hl, hw = box.c, box.s, box.hl, box.hw
  px, py = p[..., 0] - box.cx, p[..., 1] - box.cy
  qx, qy = q[..., 0] - box.cx, q[..., 1] - box.cy
  pu, qu = px * c + py * s, qx * c + qy * s  # coordinates along the box length axis
  pv, qv = -px * s + py * c, -qx * s + qy * c  # and along its width axis
  sep_u = (jnp.minimum(pu, qu) > hl) | (jnp.maximum(pu, qu) < -hl)
  sep_v = (jnp.minimum(pv, qv) > hw) | (jnp.maximum(pv, qv) < -hw)
  # Segment normal n = perp(q - p); the box centre projects at -p.n relative to the segment's line.
  nx, ny = -(qy - py), qx - px
  dist = jnp.abs(px * nx + py * ny)  # |(centre - p) . n| (the segment line holds p and q)
  radius = hl * jnp.abs(c * nx + s * ny) + hw * jnp.abs(-s * nx + c * ny)
  sep_n = dist > radius
  return ~(sep_u | sep_v | sep_n)


def segment_intersects_box(p: jax.Array, q: jax.Array, box: jax.Array) -> jax.Array:
  """Whether segments p -> q ([..., 2]) intersect boxes [..., 5] (broadcast), touching included."""
  return segment_intersects_frame(p, q, box_frame(box))


def ahead_behind(x: jax.Array, y: jax.Array, c: jax.Array, s: jax.Array, px: jax.Array, py: jax.Array,
                 ahead_deg: float = 30.0, behind_deg: float = 150.0) -> tuple[jax.Array, jax.Array]:
  """nuPlan's ``is_agent_ahead`` / ``is_agent_behind`` without trigonometry (all args broadcast).

  The angle between the heading (c, s) at (x, y) and the vector d to (px, py) is below ``ahead_deg``
  iff u.d > cos(ahead) |d|, above ``behind_deg`` iff u.d < cos(behind) |d|; compared squared, with the
  sign of u.d. A point at the pose itself is neither (nuPlan's arccos gives NaN there).
  """
  if not ahead_deg <= 90.0 <= behind_deg:
    raise ValueError(f"ahead_behind: expected ahead_deg <= 90 <= behind_deg, got {ahead_deg}, {behind_deg}")
  dx, dy = px - x, py - y
  dot = c * dx + s * dy
  norm2 = dx * dx + dy * dy
  cos2_ahead, cos2_behind = np.cos(np.deg2rad(ahead_deg)) ** 2, np.cos(np.deg2rad(behind_deg)) ** 2
  ahead = (dot > 0.0) & (dot * dot > cos2_ahead * norm2)
  behind = (dot < 0.0) & (dot * dot > cos2_behind * norm2)
  return ahead, behind


def segments_intersect(p0: jax.Array, p1: jax.Array, q0: jax.Array, q1: jax.Array) -> jax.Array:
  """Whether segments p0 -> p1 and q0 -> q1 ([..., 2], broadcast) intersect (closed; collinear
  overlaps count only when the orientation tests are exactly zero, which is measure-zero here)."""

  def orient(a, b, c):
    ab, ac = b - a, c - a
    return ab[..., 0] * ac[..., 1] - ab[..., 1] * ac[..., 0]

  d1, d2 = orient(q0, q1, p0), orient(q0, q1, p1)
  d3, d4 = orient(p0, p1, q0), orient(p0, p1, q1)
  return (d1 * d2 <= 0.0) & (d3 * d4 <= 0.0) & ~((d1 == 0.0) & (d2 == 0.0) & (d3 == 0.0) & (d4 == 0.0))


def heading_to_point(pose: jax.Array, point: jax.Array) -> jax.Array:
  """|angle| [...] between the heading of ``pose`` [..., 3] and the vector from it to ``point`` [..., 2].

  nuPlan's ``is_agent_ahead`` (< 30 deg) and ``is_agent_behind`` (> 150 deg) threshold this angle.
  """
  bearing = jnp.arctan2(point[..., 1] - pose[..., 1], point[..., 0] - pose[..., 0])
  return jnp.abs(wrap_angle(pose[..., 2] - bearing))


def project_on_polyline(points: jax.Array, polyline: jax.Array) -> jax.Array:
  """Arc length [...] of the closest point on ``polyline`` [P, 2] to each of ``points`` [..., 2].

  shapely's ``LineString.project`` (what NAVSIM's ``PDMPath.project`` calls): the nearest point over
  all segments, measured from the polyline's start. Zero-length segments are harmless.
  """
  a, b = polyline[:-1], polyline[1:]  # [P-1, 2]
  ab = b - a
  seg_len2 = jnp.sum(ab * ab, -1)
  seg_len = jnp.sqrt(seg_len2)
  start = jnp.concatenate([jnp.zeros((1,), seg_len.dtype), jnp.cumsum(seg_len)[:-1]])
  ap = points[..., None, :] - a  # [..., P-1, 2]
  t = jnp.clip(jnp.sum(ap * ab, -1) / jnp.maximum(seg_len2, 1e-12), 0.0, 1.0)
  closest = a + t[..., None] * ab
  d2 = jnp.sum((points[..., None, :] - closest) ** 2, -1)
  best = jnp.argmin(d2, axis=-1)
  arc = start + t * seg_len
  return jnp.take_along_axis(arc, best[..., None], axis=-1)[..., 0]
