"""Sensors: a front camera ray-caster and the front-view semantic BEV, both pure JAX.

Camera: a pinhole camera on the ego (``camera_forward`` ahead of the rear axle, ``camera_height`` up,
pitched down by ``camera_pitch_deg``). Every pixel's ray is intersected with the ground plane and with
every object's 3-D box (slab test); the nearest hit wins, which gives correct occlusion. The ground is
shaded from the analytic road map (asphalt with a procedural texture, lane markings widened to at
least a pixel so they do not alias away, kerbs, pavements, grass, zebra crossings, stop lines, a
parking area); boxes are shaded per face, with windows on vehicles, brake lamps and indicators on
their front and rear faces, a traffic-light gantry whose lit band shows its state, and sky with haze.

BEV: ego-centric grid over the area ahead of the rear axle with one class per cell (schema.BEV_CLASSES).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax.world import config as wconfig
from dynvla_jax.world import roads
from dynvla_jax.world import schema

# Colours (RGB in [0, 1]).
def _const(values) -> np.ndarray:
  """A float32 colour constant. NumPy, not jnp: a module-level jax array would start the XLA backend at
  import, before a command line can set the CPU device count (``jax_num_cpu_devices``)."""
  return np.asarray(values, np.float32)


SKY_TOP = _const([0.33, 0.52, 0.82])
SKY_HORIZON = _const([0.75, 0.84, 0.93])
ASPHALT = _const([0.33, 0.33, 0.35])
PARKING = _const([0.27, 0.27, 0.28])
KERB = _const([0.72, 0.72, 0.70])
PAVEMENT = _const([0.58, 0.56, 0.53])
GRASS = _const([0.27, 0.45, 0.20])
WHITE = _const([0.93, 0.93, 0.93])
YELLOW = _const([0.92, 0.78, 0.20])
VEHICLE_PALETTE = _const([[0.80, 0.10, 0.10], [0.10, 0.25, 0.70], [0.90, 0.90, 0.90], [0.15, 0.15, 0.15],
                          [0.55, 0.55, 0.58], [0.10, 0.50, 0.25], [0.85, 0.55, 0.10], [0.45, 0.20, 0.55]])
CLOTHES = _const([[0.85, 0.20, 0.20], [0.20, 0.45, 0.85], [0.95, 0.80, 0.20], [0.20, 0.65, 0.30],
                  [0.90, 0.45, 0.10], [0.75, 0.25, 0.70], [0.95, 0.95, 0.95], [0.30, 0.80, 0.80]])
GLASS = _const([0.12, 0.16, 0.22])
BRAKE_ON = _const([1.0, 0.05, 0.05])
BRAKE_OFF = _const([0.40, 0.06, 0.06])
INDICATOR_ON = _const([1.0, 0.70, 0.0])
INDICATOR_OFF = _const([0.45, 0.32, 0.10])
LAMP_ON = _const([[1.0, 0.1, 0.1], [1.0, 0.8, 0.0], [0.1, 1.0, 0.3]])  # red, yellow, green
LAMP_OFF = _const([0.12, 0.12, 0.12])
POLE = _const([0.35, 0.35, 0.38])
CONE = _const([1.0, 0.45, 0.0])

# Object kinds inside the renderer (agents use schema types; the traffic light adds two kinds).
KIND_POLE, KIND_SIGNAL = 10, 11
SIGNAL_BAND = 0.5  # m height of each of the signal head's three lamp bands
SIGNAL_BOTTOM = 5.0  # m


# Ground materials: one palette gather per pixel instead of many 3-channel selects.
(M_GRASS, M_ASPHALT, M_PAVEMENT, M_KERB, M_PARKING, M_STALL) = range(6)
GROUND_PALETTE = np.stack([GRASS, ASPHALT, PAVEMENT, KERB, PARKING, WHITE * np.float32(0.8)])
GROUND_TEXTURE = _const([0.15, 0.06, 0.05, 0.0, 0.05, 0.0])  # texture amplitude per material


def _road_query(road: roads.RoadMap, pts: jax.Array):
  """Frenet coordinates of points [..., 2] on every road and the per-road lane layout, shaped [R, 1...]
  to broadcast against them: (s, d, on_carriageway, in_junction, lane_width, lanes_fwd, lanes_back)."""
  s, d = roads.road_frenet(road, pts)  # [R, ...]
  on = roads.on_roads(road, s, d)
  shape = (-1,) + (1,) * (pts.ndim - 1)
  w = road.lane_width.reshape(shape)
  nf = road.lanes_fwd.reshape(shape).astype(jnp.float32)
  nb = road.lanes_back.reshape(shape).astype(jnp.float32)
  return s, d, on, roads.in_junction(road, pts), w, nf, nb


def ground_colour(road: roads.RoadMap, x, y, footprint):
  """Colour [..., 3] of ground points; ``footprint`` is the metres a pixel covers there."""
  pts = jnp.stack([x, y], -1)
  s, d, on, in_j, w, nf, nb = _road_query(road, pts)
  shape = w.shape
  along = (s >= 0) & (s <= road.length.reshape(shape)) & road.valid.reshape(shape)
  # Distance beyond the carriageway edge on either side (kerbs, pavements).
  beyond = jnp.maximum(-nf * w - d, d - nb * w)
  kerb = jnp.any(along & (beyond > 0) & (beyond <= 0.25), 0)
  pave = jnp.any(along & (beyond > 0.25) & (beyond <= 3.0), 0)
  carriage = jnp.any(on, axis=0) | in_j
  in_park = road.has_parking & roads.in_rectangle(road.parking, pts)
  stall = jnp.abs(jnp.mod(x - road.parking[0], 2.6) - 1.3) > 1.3 - jnp.maximum(0.06, 0.5 * footprint)
  mat = jnp.where(carriage, M_ASPHALT, jnp.where(kerb, M_KERB, jnp.where(pave, M_PAVEMENT, M_GRASS)))
  mat = jnp.where(in_park & ~carriage, jnp.where(stall, M_STALL, M_PARKING), mat)
  tex = _texture(x, y, 1.0)
  col = _palette(mat, GROUND_PALETTE) * (1.0 + _select(mat, GROUND_TEXTURE) * tex)[..., None]
  # Markings, at least ~a pixel wide so they do not alias away, blended by their pixel coverage.
  line_half = jnp.maximum(0.08, 0.6 * footprint)[None]
  centre = on & (jnp.abs(d) < line_half + 0.08)
  k = jnp.round(d / w)  # nearest lane boundary index (negative: forward side)
  divider = on & (jnp.abs(d - k * w) < line_half) & (k != 0) & (k > -nf) & (k < nb) & (jnp.mod(s, 9.0) < 3.0)
  edge = on & ((jnp.abs(d + nf * w - 0.25) < line_half) | (jnp.abs(d - nb * w + 0.25) < line_half))
  white = jnp.any(divider | edge, axis=0) & ~in_j
  yellow = jnp.any(centre, axis=0) & ~in_j
  sl = road.stop_line
  stop = (road.has_stop_line & (jnp.abs(x - sl[0, 0]) < jnp.maximum(0.25, 0.6 * footprint))
          & (y <= sl[0, 1]) & (y >= sl[1, 1]))
  zebra = (road.has_crosswalk & roads.in_rectangle(road.crosswalk, pts)
           & (jnp.mod(y - road.crosswalk[1], 1.2) < 0.6))
  paint = jnp.where(yellow, 2, jnp.where(white | stop | zebra, 1, 0))
  alpha = jnp.where(paint > 0, jnp.clip(0.2 / jnp.maximum(footprint, 1e-3), 0.35, 1.0), 0.0)[..., None]
  paint_col = jnp.where((paint == 2)[..., None], YELLOW, WHITE)
  return alpha * paint_col + (1.0 - alpha) * col


VISIBLE_OBJECTS = 6  # boxes ray-traced per frame: the nearest ones in front of the camera


def _slab(origin, dx, dy, dz, inv_dz, box):
  """Slab test of rays against one box (or per-ray boxes): entry distance, exit distance, entry face
  axis and sign, and the ray's local frame (for the hit point)."""
  cx, cy, hdg, ln, wd, z0, z1 = box
  c, s = jnp.cos(hdg), jnp.sin(hdg)
  ox, oy = origin[0] - cx, origin[1] - cy
  lox, loy, loz = c * ox + s * oy, -s * ox + c * oy, origin[2]
  ldx = c * dx + s * dy
  ldy = -s * dx + c * dy
  inv_x = 1.0 / jnp.where(jnp.abs(ldx) < 1e-9, 1e-9, ldx)
  inv_y = 1.0 / jnp.where(jnp.abs(ldy) < 1e-9, 1e-9, ldy)
  tx1, tx2 = (-0.5 * ln - lox) * inv_x, (0.5 * ln - lox) * inv_x
  ty1, ty2 = (-0.5 * wd - loy) * inv_y, (0.5 * wd - loy) * inv_y
  tz1, tz2 = (z0 - loz) * inv_dz, (z1 - loz) * inv_dz
  txn, tyn, tzn = jnp.minimum(tx1, tx2), jnp.minimum(ty1, ty2), jnp.minimum(tz1, tz2)
  tmin = jnp.maximum(jnp.maximum(txn, tyn), tzn)
  tmax = jnp.minimum(jnp.minimum(jnp.maximum(tx1, tx2), jnp.maximum(ty1, ty2)), jnp.maximum(tz1, tz2))
  return tmin, tmax, (txn, tyn, tx1 < tx2, ty1 < ty2, tz1 < tz2), (lox, loy, loz, ldx, ldy)


def _select(index: jax.Array, table: jax.Array) -> jax.Array:
  """table[index] for an int array ``index`` and a short 1-D ``table``, as a chain of selects."""
  out = jnp.full(index.shape, table[0])
  for k in range(1, table.shape[0]):
    out = jnp.where(index == k, table[k], out)
  return out


def _palette(index: jax.Array, palette: jax.Array) -> jax.Array:
  """palette[index] -> [..., 3] colours via selects."""
  return jnp.stack([_select(index, palette[:, c]) for c in range(3)], -1)


def _box_hits(origin, dirs, obj):
  """Nearest hit of every ray among the object boxes ``obj`` [7, K].

  Returns, per ray, the hit distance (inf: none), the index of the box hit, the entry face's axis
  (0 x, 1 y, 2 z, in the box frame) and sign, and the hit point in the box frame. The loop over boxes
  keeps only a running minimum (distance and index) at image size, which XLA fuses well on CPU; the
  face and hit point are recomputed once for the winning box.
  """
  dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
  inv_dz = 1.0 / jnp.where(jnp.abs(dz) < 1e-9, 1e-9, dz)
  best_t = jnp.full(dx.shape, jnp.inf)
  best_k = jnp.zeros(dx.shape, jnp.int32)
  for k in range(obj.shape[1]):
    tmin, tmax, _, _ = _slab(origin, dx, dy, dz, inv_dz, [obj[i, k] for i in range(7)])
    closer = (tmax >= tmin) & (tmin > 0.0) & (tmin < best_t)
    best_t = jnp.where(closer, tmin, best_t)
    best_k = jnp.where(closer, k, best_k)
  # Per-ray parameters of the winning box by one-hot selection (cheaper than a gather on CPU).
  params = [_select(best_k, obj[i]) for i in range(7)]
  tmin, _, (txn, tyn, lx, ly, lz), (lox, loy, loz, ldx, ldy) = _slab(origin, dx, dy, dz, inv_dz, params)
  axis = jnp.where(tmin == txn, 0, jnp.where(tmin == tyn, 1, 2))
  sign = jnp.where(axis == 0, jnp.where(lx, -1.0, 1.0), jnp.where(axis == 1, jnp.where(ly, -1.0, 1.0),
                                                                 jnp.where(lz, -1.0, 1.0)))
  local = jnp.stack([lox + tmin * ldx, loy + tmin * ldy, loz + tmin * dz], -1)
  return best_t, best_k, axis, sign, local


def _visible(obj: jax.Array, origin: jax.Array, heading: jax.Array, n: int) -> jax.Array:
  """Indices [n] of the boxes nearest to the camera among those not behind it."""
  c, s = jnp.cos(heading), jnp.sin(heading)
  rx, ry = obj[0] - origin[0], obj[1] - origin[1]
  fwd = c * rx + s * ry
  reach = 0.5 * jnp.maximum(obj[3], obj[4])
  dist = jnp.sqrt(rx * rx + ry * ry)
  key = jnp.where(fwd + reach > 0.0, dist, 1e6 + dist)
  return jnp.argsort(key)[:n]


# Object materials: an index into one palette per pixel.
OBJECT_PALETTE = np.concatenate([
    VEHICLE_PALETTE,  # 0..7
    CLOTHES,  # 8..15
    np.stack([GLASS, BRAKE_ON, BRAKE_OFF, INDICATOR_ON, INDICATOR_OFF, _const([0.95, 0.95, 0.85]),
              _const([0.15, 0.17, 0.30]), _const([0.85, 0.68, 0.55]), CONE, WHITE, POLE]),  # 16..26
    LAMP_ON, LAMP_OFF[None],  # 27..29 red, yellow, green; 30 off
])
(O_GLASS, O_BRAKE_ON, O_BRAKE_OFF, O_IND_ON, O_IND_OFF, O_HEADLAMP, O_LEGS, O_SKIN, O_CONE, O_WHITE,
 O_POLE) = range(16, 27)
O_LAMP, O_LAMP_OFF = 27, 30


def _object_colour(kind, color, brake, signal, light_state, axis, sign, local, size):
  """Colour of the hit point on one object face (all args already gathered for the hit object)."""
  wd, z1 = size[..., 1], size[..., 2]
  ly, lz = local[..., 1], local[..., 2]
  zf = lz / jnp.maximum(z1, 1e-3)
  shade = jnp.where(axis == 2, 1.0, jnp.where(axis == 0, 0.82, 0.66))
  end_face = axis == 0
  rear = end_face & (sign < 0)
  lamp_band = end_face & (zf > 0.25) & (zf < 0.60)
  yf = ly / jnp.maximum(0.5 * wd, 1e-3)  # -1 right edge .. +1 left edge (box frame, both end faces)
  outer = jnp.abs(yf) > 0.72
  inner = (jnp.abs(yf) > 0.12) & ~outer
  ind_on = jnp.where(yf > 0, (signal == 1) | (signal == 3), (signal == 2) | (signal == 3))
  vehicle = jnp.where((zf > 0.62) & (zf < 0.93) & (axis != 2), O_GLASS, color % 8)
  vehicle = jnp.where(lamp_band & inner, jnp.where(rear, jnp.where(brake, O_BRAKE_ON, O_BRAKE_OFF), O_HEADLAMP),
                      vehicle)
  vehicle = jnp.where(lamp_band & outer, jnp.where(ind_on, O_IND_ON, O_IND_OFF), vehicle)
  lit_lamp = lamp_band & (inner | outer)
  person = jnp.where(zf < 0.48, O_LEGS, jnp.where(zf < 0.86, 8 + color % 8, O_SKIN))
  cone = jnp.where((zf > 0.5) & (zf < 0.7), O_WHITE, O_CONE)
  band = jnp.floor((lz - SIGNAL_BOTTOM) / SIGNAL_BAND).astype(jnp.int32)  # 0 green, 1 yellow, 2 red
  lamp = 2 - jnp.clip(band, 0, 2)  # 0 red, 1 yellow, 2 green
  lit = (((light_state == 3) & (lamp == 0)) | ((light_state == 2) & (lamp == 1))
         | ((light_state == 1) & (lamp == 2))) & end_face & (sign > 0)
  signal_mat = jnp.where(lit, O_LAMP + lamp, O_LAMP_OFF)
  mat = jnp.where(kind == schema.VEHICLE, vehicle, cone)
  mat = jnp.where((kind == schema.PEDESTRIAN) | (kind == schema.CYCLIST), person, mat)
  mat = jnp.where(kind == KIND_POLE, O_POLE, mat)
  mat = jnp.where(kind == KIND_SIGNAL, signal_mat, mat)
  emissive = ((kind == schema.VEHICLE) & lit_lamp) | ((kind == KIND_SIGNAL) & lit)
  return jnp.asarray(OBJECT_PALETTE)[mat] * jnp.where(emissive, 1.0, shade)[..., None]


def horizon_row(cfg: wconfig.WorldConfig) -> int:
  """First image row with any ray pointing at the ground (rows above it see only sky and objects)."""
  down = np.any(camera_rays(cfg)[..., 2] < -1e-4, axis=1)
  return int(np.argmax(down)) if down.any() else cfg.image_height


def camera_rays(cfg: wconfig.WorldConfig) -> np.ndarray:
  """Unit ray directions [H, W, 3] in the ego frame (x forward, y left, z up)."""
  h, w = cfg.image_height, cfg.image_width
  f = 0.5 * w / math.tan(math.radians(cfg.camera_hfov_deg) / 2)
  j, i = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
  right = (j - 0.5 * w) / f
  down = (i - 0.5 * h) / f
  fwd, left, up = np.ones_like(right), -right, -down
  p = math.radians(cfg.camera_pitch_deg)
  d = np.stack([fwd * math.cos(p) + up * math.sin(p), left, -fwd * math.sin(p) + up * math.cos(p)], -1)
  return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)


def _texture(x, y, scale):
  """Cheap deterministic ground texture in [-1, 1]: two crossed triangle waves (no transcendentals),
  so motion shows on plain asphalt and grass."""
  a = jnp.abs(jnp.mod(0.93 * scale * x + 0.37 * scale * y, 1.0) - 0.5)
  b = jnp.abs(jnp.mod(0.61 * scale * y - 0.29 * scale * x + 0.5 * a, 1.0) - 0.5)
  return 4.0 * (a * b) * 4.0 - 1.0


def render_camera(cfg: wconfig.WorldConfig, rays: jax.Array, ego_pose: jax.Array, obj: jax.Array,
                  obj_kind: jax.Array, obj_color: jax.Array, obj_brake: jax.Array, obj_signal: jax.Array,
                  road: roads.RoadMap, light_state: jax.Array) -> jax.Array:
  """One camera image uint8 [H, W, 3].

  Args:
    rays: camera_rays(cfg) [H, W, 3].
    ego_pose: rear-axle (x, y, heading) in the world.
    obj: [7, K] boxes (cx, cy, heading, length, width, z_bottom, z_top); invalid ones far away.
    obj_kind, obj_color, obj_brake, obj_signal: [K].
    light_state: the traffic light's state now (schema.LIGHT_STATES index).
  """
  c, s = jnp.cos(ego_pose[2]), jnp.sin(ego_pose[2])
  dirs = jnp.stack([c * rays[..., 0] - s * rays[..., 1], s * rays[..., 0] + c * rays[..., 1], rays[..., 2]], -1)
  origin = jnp.stack([ego_pose[0] + cfg.camera_forward * c, ego_pose[1] + cfg.camera_forward * s,
                      jnp.float32(cfg.camera_height)])
  # Ground, only on the rows that can see it (the horizon row is fixed: the ground is flat).
  h0 = horizon_row(cfg)
  dl = dirs[h0:]
  down = dl[..., 2] < -1e-4
  t_ground = jnp.where(down, -origin[2] / jnp.where(down, dl[..., 2], -1.0), jnp.inf)
  f = 0.5 * cfg.image_width / math.tan(math.radians(cfg.camera_hfov_deg) / 2)
  # Metres a pixel covers on the ground (longer along the view direction at grazing angles).
  footprint = t_ground / f * (1.0 + 0.35 / jnp.maximum(-dl[..., 2], 0.05))
  gx = jnp.where(down, origin[0] + t_ground * dl[..., 0], 0.0)
  gy = jnp.where(down, origin[1] + t_ground * dl[..., 1], 0.0)
  ground = ground_colour(road, gx, gy, jnp.where(down, footprint, 1.0))
  pad = lambda a, v: jnp.concatenate([jnp.full((h0,) + a.shape[1:], v, a.dtype), a], 0)  # noqa: E731
  ground, t_ground, down = pad(ground, 0.0), pad(t_ground, jnp.inf), pad(down, False)
  # Sky gradient by elevation.
  elev = jnp.clip(dirs[..., 2] * 3.0, 0.0, 1.0)[..., None]
  sky = SKY_HORIZON * (1 - elev) + SKY_TOP * elev
  # Boxes: the nearest VISIBLE_OBJECTS in front of the camera.
  vis = _visible(obj, origin, ego_pose[2], min(VISIBLE_OBJECTS, obj.shape[1]))
  obj_v = obj[:, vis]
  t_near, k_near, axis, sign, local_n = _box_hits(origin, dirs, obj_v)
  size = jnp.stack([_select(k_near, obj_v[3]), _select(k_near, obj_v[4]), _select(k_near, obj_v[6])], -1)
  pick = lambda a: _select(k_near, a[vis])  # noqa: E731
  obj_col = _object_colour(pick(obj_kind), pick(obj_color), pick(obj_brake.astype(jnp.int32)) > 0,
                           pick(obj_signal), light_state, axis, sign, local_n, size)
  box_first = t_near < t_ground
  col = jnp.where(box_first[..., None], obj_col, jnp.where(down[..., None], ground, sky))
  dist = jnp.minimum(t_near, t_ground)
  haze = (1.0 - jnp.exp(-jnp.where(jnp.isfinite(dist), dist, 1e4) / 180.0))[..., None]
  col = jnp.where((box_first | down)[..., None], col * (1 - haze) + SKY_HORIZON * haze, col)
  return jnp.clip(jnp.round(col * 255.0), 0, 255).astype(jnp.uint8)


def bev_cells(cfg: wconfig.WorldConfig) -> np.ndarray:
  """Cell centres [Hb, Wb, 2] in the ego frame: row i forward, column j from left to right."""
  xs = (np.arange(cfg.bev_height) + 0.5) * cfg.bev_forward_m / cfg.bev_height
  ys = cfg.bev_lateral_m * (0.5 - (np.arange(cfg.bev_width) + 0.5) / cfg.bev_width)
  gx, gy = np.meshgrid(xs, ys, indexing="ij")
  return np.stack([gx, gy], -1).astype(np.float32)


def render_bev(cfg: wconfig.WorldConfig, cells: jax.Array, ego_pose: jax.Array, agent_box: jax.Array,
               agent_kind: jax.Array, agent_valid: jax.Array, road: roads.RoadMap) -> jax.Array:
  """One BEV map uint8 [Hb, Wb] (schema.BEV_CLASSES) around ``ego_pose``; agent_box [A, 5] world."""
  c, s = jnp.cos(ego_pose[2]), jnp.sin(ego_pose[2])
  x = ego_pose[0] + c * cells[..., 0] - s * cells[..., 1]
  y = ego_pose[1] + s * cells[..., 0] + c * cells[..., 1]
  pts = jnp.stack([x, y], -1)
  cell = max(cfg.bev_forward_m / cfg.bev_height, cfg.bev_lateral_m / cfg.bev_width)
  _, df, on, in_j, w, nf, nb = _road_query(road, pts)
  k = jnp.round(df / w)
  marking = on & (jnp.abs(df - k * w) < 0.5 * cell) & (k > -nf - 0.5) & (k < nb + 0.5) & ~in_j[None]
  cls = jnp.where(jnp.any(on, 0) | in_j, 1, 0)
  cls = jnp.where(jnp.any(marking, 0), 2, cls)
  # Agents: point-in-box per cell, one agent at a time (cells within 0.35 cell of a box count, so
  # pedestrians and cones stay visible at coarse resolutions). Vehicles are drawn last and win.
  agent_cls = jnp.where(agent_kind == schema.VEHICLE, 3, jnp.where(agent_kind == schema.STATIC, 5, 4))
  rank = jnp.zeros_like(cls)
  for a in range(agent_box.shape[0]):
    b = agent_box[a]
    ca, sa = jnp.cos(b[2]), jnp.sin(b[2])
    dx, dy = x - b[0], y - b[1]
    inside = ((jnp.abs(ca * dx + sa * dy) <= 0.5 * b[3] + 0.35 * cell)
              & (jnp.abs(-sa * dx + ca * dy) <= 0.5 * b[4] + 0.35 * cell) & agent_valid[a])
    r = jnp.where(agent_kind[a] == schema.VEHICLE, 3, jnp.where(agent_kind[a] == schema.STATIC, 1, 2))
    take = inside & (r > rank)
    cls = jnp.where(take, agent_cls[a], cls)
    rank = jnp.where(take, r, rank)
  return cls.astype(jnp.uint8)
