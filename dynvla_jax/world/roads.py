"""Analytic road maps: constant-curvature multi-lane roads, one rectangular junction, a stop line,
a zebra crossing and a parking area.

Every road r is a reference line (the line between its two driving directions) that starts at
``pose[r]`` = (x, y, heading) and runs ``length[r]`` metres with constant signed curvature
``curvature[r]`` (left positive; 0 is straight). A point is described on road r by Frenet coordinates
(s, d): arc length along the reference line and signed lateral offset (left positive). Right-hand
traffic: the ``lanes_fwd`` lanes that travel along +s lie at d in [-lanes_fwd * w, 0], the
``lanes_back`` oncoming lanes at d in [0, lanes_back * w].

Analytic geometry keeps every query O(1) per point and road, so the camera renderer, the BEV and the
PDM score classify hundreds of thousands of points per scene without polylines. ``polygons`` samples
the same geometry into plain polygons for re-checking with an independent geometry library.
"""

from __future__ import annotations

from flax import struct
import jax
import jax.numpy as jnp

MAX_ROADS = 2  # road 0 carries the ego; road 1 is the cross road of a junction
LANE_SLOTS = 8  # lane ids: road * 2 * LANE_SLOTS + (0..7 forward | 8..15 oncoming)
NO_LANE = -1
JUNCTION_LANE = -2
_EPS_CURV = 1e-4  # below it: the first-order (small-curvature) expansion, exact to O(k^2 s^3)


@struct.dataclass
class RoadMap:
  """Static road layout of one scene (add a leading batch axis for a batch of scenes)."""

  pose: jax.Array  # float32 [R, 3] reference-line start (x, y, heading)
  curvature: jax.Array  # float32 [R] signed curvature of the reference line, 1/m
  length: jax.Array  # float32 [R] m
  lanes_fwd: jax.Array  # int32 [R] lanes along +s (right of the reference line)
  lanes_back: jax.Array  # int32 [R] oncoming lanes (left of the reference line)
  lane_width: jax.Array  # float32 [R] m
  valid: jax.Array  # bool [R]
  junction: jax.Array  # float32 [5] oriented rectangle (cx, cy, heading, half_length, half_width)
  has_junction: jax.Array  # bool []
  stop_line: jax.Array  # float32 [2, 2] segment across the ego's forward lanes before the junction
  has_stop_line: jax.Array  # bool []
  crosswalk: jax.Array  # float32 [5] oriented rectangle of the zebra crossing
  has_crosswalk: jax.Array  # bool []
  parking: jax.Array  # float32 [5] oriented rectangle of a (non-drivable) parking area
  has_parking: jax.Array  # bool []


def _rot(theta: jax.Array) -> tuple[jax.Array, jax.Array]:
  return jnp.cos(theta), jnp.sin(theta)


def wrap_angle(a: jax.Array) -> jax.Array:
  """Angle to (-pi, pi]."""
  return jnp.arctan2(jnp.sin(a), jnp.cos(a))


def frenet(pose: jax.Array, curvature: jax.Array, points: jax.Array) -> tuple[jax.Array, jax.Array]:
  """(s, d) of ``points`` [..., 2] on one reference line given by ``pose`` [3] and ``curvature`` []."""
  c, s_ = _rot(pose[2])
  dx = points[..., 0] - pose[0]
  dy = points[..., 1] - pose[1]
  qx = c * dx + s_ * dy  # reference-line frame at s = 0
  qy = -s_ * dx + c * dy
  straight = jnp.abs(curvature) < _EPS_CURV
  k = jnp.where(straight, 1.0, curvature)  # safe curvature for the curved branch
  sign = jnp.sign(k)
  vx, vy = qx, qy - 1.0 / k  # from the centre of curvature (0, 1/k)
  dist = jnp.sqrt(vx * vx + vy * vy)
  d_curved = 1.0 / k - sign * dist
  s_curved = jnp.arctan2(sign * vx, -sign * vy) / k
  # Nearly straight: x = s (1 - k d), y = d + k s^2 / 2 to first order in k (1/k would lose float32
  # precision).
  d_small = qy - 0.5 * curvature * qx * qx
  s_small = qx * (1.0 + curvature * d_small)
  return jnp.where(straight, s_small, s_curved), jnp.where(straight, d_small, d_curved)


def frenet_to_xy(pose: jax.Array, curvature: jax.Array, s: jax.Array, d: jax.Array) -> jax.Array:
  """World (x, y, heading) [..., 3] of Frenet points (heading of the reference line at s)."""
  straight = jnp.abs(curvature) < _EPS_CURV
  k = jnp.where(straight, 1.0, curvature)
  ks = k * s
  lx_curved = (1.0 / k - d) * jnp.sin(ks)
  ly_curved = 1.0 / k - (1.0 / k - d) * jnp.cos(ks)
  lx = jnp.where(straight, s * (1.0 - curvature * d), lx_curved)
  ly = jnp.where(straight, d + 0.5 * curvature * s * s, ly_curved)
  heading = pose[2] + curvature * s
  c, s_ = _rot(pose[2])
  x = pose[0] + c * lx - s_ * ly
  y = pose[1] + s_ * lx + c * ly
  return jnp.stack([x, y, wrap_angle(heading)], axis=-1)


def road_frenet(road: RoadMap, points: jax.Array) -> tuple[jax.Array, jax.Array]:
  """(s, d) of ``points`` [..., 2] on every road: two arrays [R, ...]."""
  return jax.vmap(frenet, in_axes=(0, 0, None))(road.pose, road.curvature, points)


def in_rectangle(rect: jax.Array, points: jax.Array) -> jax.Array:
  """``points`` [..., 2] inside the oriented rectangle (cx, cy, heading, half_length, half_width)."""
  c, s_ = _rot(rect[2])
  dx = points[..., 0] - rect[0]
  dy = points[..., 1] - rect[1]
  u = c * dx + s_ * dy
  v = -s_ * dx + c * dy
  return (jnp.abs(u) <= rect[3]) & (jnp.abs(v) <= rect[4])


def on_roads(road: RoadMap, s: jax.Array, d: jax.Array) -> jax.Array:
  """[R, ...] whether each Frenet point lies on its road's carriageway."""
  w = road.lane_width.reshape((-1,) + (1,) * (s.ndim - 1))
  ln = road.length.reshape(w.shape)
  nf = road.lanes_fwd.reshape(w.shape)
  nb = road.lanes_back.reshape(w.shape)
  ok = road.valid.reshape(w.shape)
  return ok & (s >= 0.0) & (s <= ln) & (d >= -nf * w) & (d <= nb * w)


def in_junction(road: RoadMap, points: jax.Array) -> jax.Array:
  return road.has_junction & in_rectangle(road.junction, points)


def drivable(road: RoadMap, points: jax.Array) -> jax.Array:
  """Whether ``points`` [..., 2] lie on the drivable area (any road carriageway or the junction)."""
  s, d = road_frenet(road, points)
  return jnp.any(on_roads(road, s, d), axis=0) | in_junction(road, points)


def lane_id(road: RoadMap, points: jax.Array) -> jax.Array:
  """Lane id of each point [...]: ``NO_LANE`` off the roads, ``JUNCTION_LANE`` inside the junction,
  else road * 2 * LANE_SLOTS + lane index (0.. forward lanes from the reference line outwards,
  LANE_SLOTS.. oncoming lanes)."""
  s, d = road_frenet(road, points)
  on = on_roads(road, s, d)
  w = road.lane_width.reshape((-1,) + (1,) * (s.ndim - 1))
  fwd = d < 0.0
  nf = road.lanes_fwd.reshape(w.shape)
  nb = road.lanes_back.reshape(w.shape)
  idx_f = jnp.clip(jnp.floor(-d / w), 0, nf - 1)
  idx_b = jnp.clip(jnp.floor(d / w), 0, nb - 1)
  r = jnp.arange(road.valid.shape[0]).reshape(w.shape)
  ids = r * 2 * LANE_SLOTS + jnp.where(fwd, idx_f, LANE_SLOTS + idx_b)
  ids = jnp.where(on, ids, NO_LANE).astype(jnp.int32)
  # The first road whose carriageway holds the point names its lane.
  first = jnp.argmax(on, axis=0)
  ids = jnp.take_along_axis(ids, first[None], axis=0)[0]
  return jnp.where(in_junction(road, points), JUNCTION_LANE, ids)


def lane_is_forward(ids: jax.Array) -> jax.Array:
  """Whether a lane id travels along its road's +s direction."""
  return (ids >= 0) & ((ids % (2 * LANE_SLOTS)) < LANE_SLOTS)


def transform(road: RoadMap, origin: jax.Array) -> RoadMap:
  """The map expressed in the frame of ``origin`` = (x, y, heading) given in the map's frame."""
  c, s_ = _rot(origin[2])

  def pts(p):
    dx, dy = p[..., 0] - origin[0], p[..., 1] - origin[1]
    return jnp.stack([c * dx + s_ * dy, -s_ * dx + c * dy], axis=-1)

  def pose(p):
    return jnp.concatenate([pts(p[..., :2]), wrap_angle(p[..., 2:3] - origin[2])], axis=-1)

  def rect(r):
    return jnp.concatenate([pose(r[:3]), r[3:]], axis=-1)

  return road.replace(pose=pose(road.pose), junction=rect(road.junction), stop_line=pts(road.stop_line),
                      crosswalk=rect(road.crosswalk), parking=rect(road.parking))


def rectangle_corners(rect):
  """Corners [4, 2] of an oriented rectangle (numpy or jax), counter-clockwise from front-left."""
  import numpy as np
  xp = jnp if isinstance(rect, jax.Array) else np
  c, s_ = xp.cos(rect[2]), xp.sin(rect[2])
  hl, hw = rect[3], rect[4]
  local = xp.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
  return xp.stack([rect[0] + c * local[:, 0] - s_ * local[:, 1], rect[1] + s_ * local[:, 0] + c * local[:, 1]],
                  axis=-1)


def polygons(road: RoadMap, spacing: float = 1.0) -> dict[str, list]:
  """Plain numpy polygons of one (unbatched) map, for independent re-checks (e.g. with shapely).

  Returns {"drivable": [...], "lanes": [(lane_id, polygon), ...], "junction": polygon or None}; each
  polygon is a float64 array [N, 2] in the map's frame. Curved edges are sampled every ``spacing`` m.
  """
  import numpy as np

  road = jax.tree.map(np.asarray, road)
  out: dict[str, list] = {"drivable": [], "lanes": [], "junction": None}
  for r in range(road.valid.shape[0]):
    if not road.valid[r]:
      continue
    n = max(2, int(np.ceil(road.length[r] / spacing)) + 1)
    s = np.linspace(0.0, float(road.length[r]), n)
    w = float(road.lane_width[r])
    nf, nb = int(road.lanes_fwd[r]), int(road.lanes_back[r])

    def strip(d0, d1):
      a = np.asarray(frenet_to_xy(road.pose[r], road.curvature[r], s, np.full_like(s, d0)))[:, :2]
      b = np.asarray(frenet_to_xy(road.pose[r], road.curvature[r], s, np.full_like(s, d1)))[:, :2]
      return np.concatenate([a, b[::-1]], axis=0).astype(np.float64)

    out["drivable"].append(strip(-nf * w, nb * w))
    for i in range(nf):
      out["lanes"].append((r * 2 * LANE_SLOTS + i, strip(-(i + 1) * w, -i * w)))
    for i in range(nb):
      out["lanes"].append((r * 2 * LANE_SLOTS + LANE_SLOTS + i, strip(i * w, (i + 1) * w)))
  if road.has_junction:
    out["junction"] = rectangle_corners(road.junction).astype(np.float64)
    out["drivable"].append(out["junction"])
  return out
