"""Procedural scenario layouts: one PRNG key and a family index -> roads, route, agents and lights.

Every family is built by the same code path (so it vmaps without branches): all random draws are
made for every scene, and the family selects among them with ``jnp.where``. Times are seconds
relative to t (the sample's current frame); the simulation starts at t - frame_dt (frame O_{t-1}).

Agent slots (``SLOT_*``) have fixed roles so that a scenario's key actors are easy to find:
the ego-lane leader, the cut-in / adjacent vehicle, a second adjacent vehicle, two oncoming vehicles,
two cross-road vehicles, two vulnerable road users and three static slots (parked cars, cones).
"""

from __future__ import annotations

from flax import struct
import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax.world import agents
from dynvla_jax.world import config as wconfig
from dynvla_jax.world import roads
from dynvla_jax.world import route as route_lib
from dynvla_jax.world import schema
from dynvla_jax.world.vehicle import EGO_FRONT_LENGTH

(SLOT_LEADER, SLOT_ADJ, SLOT_ADJ2, SLOT_ONC, SLOT_ONC2, SLOT_CROSS, SLOT_CROSS2, SLOT_VRU, SLOT_VRU2,
 SLOT_STATIC) = range(10)
NUM_STATIC = 3  # slots SLOT_STATIC .. SLOT_STATIC + 2 (more slots, if max_agents > 12, stay empty)
FAM = {name: i for i, name in enumerate(wconfig.FAMILIES)}
INF = np.float32(np.inf)  # NumPy: a jax scalar here would start the XLA backend at import
EGO_START_S = 40.0  # ego's arc length on road 0 at the first simulated state
ROUTE_BACK = 20.0  # route starts this far behind the ego's first state
JUNCTION_MARGIN = 6.0  # the junction plaza extends this far beyond the roads' overlap
SIDEWALK = 3.0  # m of pavement beyond each kerb


@struct.dataclass
class LightPlan:
  """The ego road's traffic light: green until ``yellow``, yellow until ``red``, red until ``green``."""

  present: jax.Array  # bool
  yellow: jax.Array
  red: jax.Array
  green: jax.Array
  pose: jax.Array  # (x, y, heading) of the signal head's pole, facing the ego

  def state(self, t: jax.Array) -> jax.Array:
    s = jnp.where(t < self.yellow, 1, jnp.where(t < self.red, 2, jnp.where(t < self.green, 3, 1)))
    return jnp.where(self.present, s, 0).astype(jnp.int32)


@struct.dataclass
class Scenario:
  family: jax.Array  # int32 index into config.FAMILIES
  road: roads.RoadMap
  route: jax.Array  # [route.ROUTE_DENSE, 3]
  ego_u0: jax.Array  # ego's route arc length at the first simulated state
  ego_v0: jax.Array
  speed_limit: jax.Array
  stop_u: jax.Array  # route arc length of the stop line (inf: none)
  stop_s: jax.Array  # road-0 arc length of the stop line (inf: none)
  lane_change_left: jax.Array  # bool: the expert may propose a lane change to the left
  lane_change_right: jax.Array
  command: jax.Array  # int32 schema.COMMANDS
  light: LightPlan
  plan: agents.AgentPlan


def _u(key, lo, hi, shape=()):
  return jax.random.uniform(key, shape, jnp.float32, lo, hi)


def _choice(key, values, probs=None):
  values = jnp.asarray(values)
  idx = jax.random.choice(key, values.shape[0], p=None if probs is None else jnp.asarray(probs))
  return values[idx]


def sample(key: jax.Array, family: jax.Array, cfg: wconfig.WorldConfig) -> Scenario:
  """One scenario of ``family`` (an int32 index into ``config.FAMILIES``)."""
  keys = iter(jax.random.split(key, 160))
  k = lambda: next(keys)  # noqa: E731
  is_ = lambda name: family == FAM[name]  # noqa: E731
  junction = is_("traffic_light") | is_("turn_left") | is_("turn_right")
  turn = is_("turn_left") | is_("turn_right")
  t_hist = cfg.history_steps * wconfig.SIM_DT  # the first state is at -t_hist

  # --- Road 0 (the ego's road) ------------------------------------------------------------------
  w = _u(k(), 3.2, 3.8)
  one_lane_ok = is_("lane_follow") | is_("give_way") | is_("emergency_brake")
  nf = jnp.where(one_lane_ok & (_u(k(), 0, 1) < 0.3), 1, _choice(k(), [2, 3], [0.6, 0.4])).astype(jnp.int32)
  nb = _choice(k(), [1, 2], [0.6, 0.4]).astype(jnp.int32)
  limit = _choice(k(), [11.1, 13.9, 16.7])
  curved = (is_("lane_follow") & (_u(k(), 0, 1) < 0.5)) | (is_("emergency_brake") & (_u(k(), 0, 1) < 0.3))
  kappa0 = jnp.where(curved, _choice(k(), [-1.0, 1.0]) * _u(k(), 1 / 350, 1 / 130), 0.0)
  limit = jnp.where(curved, jnp.minimum(limit, jnp.sqrt(2.0 / jnp.maximum(jnp.abs(kappa0), 1e-4))), limit)

  # Ego lane: 0 is next to the centre line, nf - 1 is next to the kerb.
  lane_rand = jnp.floor(_u(k(), 0, 1) * nf).astype(jnp.int32)
  ego_lane = jnp.where(is_("turn_left"), 0, jnp.where(is_("turn_right") | is_("overtaking"), nf - 1, lane_rand))
  d_ego = -(ego_lane + 0.5) * w
  ego_v0 = limit * jnp.where(turn, _u(k(), 0.35, 0.6), _u(k(), 0.65, 1.0))
  s_t = EGO_START_S + ego_v0 * t_hist  # the ego's approximate arc length at t

  # --- Junction and road 1 ----------------------------------------------------------------------
  n1 = _choice(k(), [1, 2], [0.5, 0.5]).astype(jnp.int32)
  w1 = _u(k(), 3.2, 3.8)
  hw1 = n1 * w1  # half width of road 1
  dist_j = jnp.where(turn, _u(k(), 4.0, 20.0), _u(k(), 25.0, 55.0))
  s_j = s_t + dist_j + hw1 + JUNCTION_MARGIN  # road 1's reference line on road 0
  len0 = jnp.where(turn, s_j + hw1 + JUNCTION_MARGIN, 600.0)
  len1 = 300.0
  road_pose = jnp.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], jnp.float32)
  road_pose = road_pose.at[1].set(jnp.stack([s_j, len1 / 2, -jnp.pi / 2]))
  y_c = 0.5 * (nb - nf) * w
  junction_rect = jnp.stack([s_j, y_c, 0.0, hw1 + JUNCTION_MARGIN, 0.5 * (nf + nb) * w + JUNCTION_MARGIN])
  stop_x = s_j - hw1 - JUNCTION_MARGIN - 0.5
  stop_line = jnp.stack([jnp.stack([stop_x, 0.0]), jnp.stack([stop_x, -nf * w])])

  # --- Zebra crossing (give way) and parking area ----------------------------------------------
  t_arrive = _u(k(), 2.0, 3.5)
  s_cw = s_t + EGO_FRONT_LENGTH + ego_v0 * t_arrive
  crosswalk = jnp.stack([s_cw, y_c, 0.0, 2.0, 0.5 * (nf + nb) * w])
  has_parking = ~junction & (_u(k(), 0, 1) < 0.4) & ~curved
  s_park = s_t + _u(k(), 10.0, 50.0)
  parking = jnp.stack([s_park, -nf * w - SIDEWALK - 0.3 - 6.0, 0.0, _u(k(), 10.0, 18.0), 5.5])

  road = roads.RoadMap(
      pose=road_pose,
      curvature=jnp.stack([kappa0, 0.0]),
      length=jnp.stack([len0, jnp.float32(len1)]),
      lanes_fwd=jnp.stack([nf, n1]).astype(jnp.int32),
      lanes_back=jnp.stack([nb, n1]).astype(jnp.int32),
      lane_width=jnp.stack([w, w1]),
      valid=jnp.stack([jnp.bool_(True), junction]),
      junction=junction_rect, has_junction=junction,
      stop_line=stop_line, has_stop_line=is_("traffic_light"),
      crosswalk=crosswalk, has_crosswalk=is_("give_way"),
      parking=parking, has_parking=has_parking,
  )

  # --- Route --------------------------------------------------------------------------------------
  s_r0 = EGO_START_S - ROUTE_BACK
  start = roads.frenet_to_xy(road.pose[0], kappa0, s_r0, d_ego)
  kappa_lane = kappa0 / (1.0 - kappa0 * d_ego)
  turn_dir = jnp.where(is_("turn_left"), 1.0, jnp.where(is_("turn_right"), -1.0, 0.0))
  # Right turn: into road 1's kerb-side forward lane (x = s_j - (n1 - 0.5) w1); left turn: into its
  # far oncoming-direction lane next to the centre line (x = s_j + 0.5 w1).
  x_exit = jnp.where(is_("turn_right"), s_j - (n1 - 0.5) * w1, s_j + 0.5 * w1)
  radius = jnp.where(is_("turn_right"), 9.0, x_exit - (s_j - hw1 - 2.0))
  lead = x_exit - radius - start[0]
  dense = route_lib.build(start, lead, kappa_lane, turn_dir, radius)
  ego_u0 = jnp.float32(ROUTE_BACK)
  stop_u = jnp.where(is_("traffic_light"), stop_x - start[0], INF)
  stop_s = jnp.where(is_("traffic_light"), stop_x, INF)
  command = jnp.where(is_("turn_left"), 0, jnp.where(is_("turn_right"), 2, 1))
  command = jnp.where(~turn & (_u(k(), 0, 1) < 0.05), 3, command).astype(jnp.int32)

  # --- Traffic light ------------------------------------------------------------------------------
  mode = jnp.floor(_u(k(), 0, 4)).astype(jnp.int32)  # 0 green, 1 turns yellow/red, 2 red, 3 red->green
  t_y = jnp.where(mode == 1, _u(k(), -1.5, 1.5), jnp.where(mode >= 2, -100.0, INF))
  t_g = jnp.where(mode == 2, _u(k(), 5.0, 12.0), jnp.where(mode == 3, _u(k(), 0.5, 3.0), INF))
  light = LightPlan(present=is_("traffic_light"), yellow=t_y, red=t_y + 3.0, green=t_g,
                    pose=jnp.stack([s_j + hw1 + 1.0, -nf * w - 1.5, jnp.pi]))
  # When will the light be red as a constant-velocity ego reaches the junction? Then cross traffic flows.
  t_cv = dist_j / jnp.maximum(ego_v0, 1.0)
  red_at_cv = (light.state(t_cv) == 3) | (light.state(t_cv + 1.0) == 3)

  # --- Agents -------------------------------------------------------------------------------------
  A = cfg.max_agents
  f32 = lambda v: jnp.full((A,), v, jnp.float32)  # noqa: E731
  p = dict(
      valid=jnp.zeros((A,), bool), kind=jnp.zeros((A,), jnp.int32), road=jnp.zeros((A,), jnp.int32),
      direction=f32(1.0), s0=f32(-1e3), d0=f32(0.0), v0=f32(0.0), v_des=f32(0.0),
      length=f32(4.6), width=f32(1.9), height=f32(1.5),
      color=jax.random.randint(k(), (A,), 0, 8), moving=jnp.ones((A,), bool),
      obeys_light=jnp.ones((A,), bool), lc_indicator=f32(INF), lc_start=f32(INF), lc_duration=f32(3.0),
      lc_target=f32(0.0), brake_time=f32(INF), brake_decel=f32(0.0), walk_time=f32(INF),
      walk_speed=f32(0.0), walk_end=f32(0.0), hazard=jnp.zeros((A,), bool))

  def put(slot, **kw):
    for name, val in kw.items():
      p[name] = p[name].at[slot].set(jnp.asarray(val, p[name].dtype))

  # Vehicle sizes: cars mostly, vans and trucks sometimes.
  veh_len = _choice(k(), [4.4, 4.8, 5.2, 6.5, 10.0], [0.3, 0.3, 0.2, 0.12, 0.08])
  s0_ego = EGO_START_S

  # Ego-lane leader.
  lead_gap = jnp.where(is_("emergency_brake"), _u(k(), 10.0, 24.0),
                       jnp.where(is_("overtaking"), _u(k(), 32.0, 55.0), _u(k(), 18.0, 50.0)))
  lead_len = jnp.where(is_("overtaking"), _choice(k(), [4.6, 10.0, 12.0]), veh_len)
  lead_s = s0_ego + EGO_FRONT_LENGTH + lead_gap + 0.5 * lead_len
  stopped_lead = is_("overtaking") & (_u(k(), 0, 1) < 0.5)
  slows = _u(k(), 0, 1) < 0.4
  lead_v = jnp.where(is_("emergency_brake"), ego_v0 * _u(k(), 0.9, 1.1),
                     jnp.where(is_("overtaking"), jnp.where(stopped_lead, 0.0, _u(k(), 1.5, 4.0)),
                               limit * _u(k(), 0.5, 1.0)))
  has_lead = (is_("lane_follow") & (_u(k(), 0, 1) < 0.65)) | is_("emergency_brake") | is_("overtaking") | (
      is_("traffic_light") & (_u(k(), 0, 1) < 0.75)) | (is_("cut_in") & (_u(k(), 0, 1) < 0.3))
  put(SLOT_LEADER, valid=has_lead, kind=schema.VEHICLE, s0=lead_s, d0=d_ego, v0=lead_v, v_des=lead_v,
      length=lead_len, width=jnp.where(lead_len > 8, 2.5, 1.9), height=jnp.where(lead_len > 8, 3.2, 1.5),
      moving=~stopped_lead, hazard=stopped_lead,
      # Emergency brake: hard, from about t. Lane following: sometimes the leader slows for traffic.
      brake_time=jnp.where(is_("emergency_brake"), _u(k(), -0.7, 0.7),
                           jnp.where(is_("lane_follow") & slows, _u(k(), -0.5, 2.0), INF)),
      brake_decel=jnp.where(is_("emergency_brake"), _u(k(), 4.5, 7.0), _u(k(), 1.0, 2.5)))

  # Adjacent lane: the cut-in vehicle, or ordinary adjacent traffic (never in overtaking's free lane).
  left_ok = ego_lane > 0
  right_ok = ego_lane < nf - 1
  go_left = jnp.where(left_ok & right_ok, _u(k(), 0, 1) < 0.5, left_ok)
  adj_lane = jnp.where(go_left, ego_lane - 1, ego_lane + 1)
  adj_d = -(adj_lane + 0.5) * w
  cut_ind = _u(k(), -1.5, -0.3)
  cut_v = ego_v0 * _u(k(), 0.7, 0.9)
  adj_s = jnp.where(is_("cut_in"), s0_ego + _u(k(), 10.0, 22.0), s0_ego + _u(k(), -25.0, 45.0))
  adj_v = jnp.where(is_("cut_in"), cut_v, limit * _u(k(), 0.7, 1.0))
  has_adj = (left_ok | right_ok) & (is_("cut_in") | (~is_("overtaking") & ~turn & (_u(k(), 0, 1) < 0.6)))
  put(SLOT_ADJ, valid=has_adj, kind=schema.VEHICLE, s0=adj_s, d0=adj_d, v0=adj_v, v_des=adj_v,
      length=jnp.minimum(veh_len, 5.2),
      lc_indicator=jnp.where(is_("cut_in"), cut_ind, INF),
      lc_start=jnp.where(is_("cut_in"), cut_ind + _u(k(), 0.8, 1.6), INF),
      lc_duration=_u(k(), 2.5, 3.5), lc_target=d_ego)
  # A second vehicle in some other forward lane.
  other_lane = jnp.floor(_u(k(), 0, 1) * nf).astype(jnp.int32)
  has_adj2 = (other_lane != ego_lane) & ~is_("overtaking") & ~turn & (_u(k(), 0, 1) < 0.5)
  v2 = limit * _u(k(), 0.7, 1.0)
  put(SLOT_ADJ2, valid=has_adj2, kind=schema.VEHICLE, s0=s0_ego + _u(k(), -30.0, 60.0),
      d0=-(other_lane + 0.5) * w, v0=v2, v_des=v2)

  # Oncoming traffic (in junction scenes: already past the junction, coming towards the ego).
  for slot in (SLOT_ONC, SLOT_ONC2):
    lane_b = jnp.floor(_u(k(), 0, 1) * nb).astype(jnp.int32)
    s_onc = jnp.where(junction, _u(k(), s0_ego, s_j - hw1 - JUNCTION_MARGIN - 8.0), s0_ego + _u(k(), 10.0, 140.0))
    v_onc = limit * _u(k(), 0.7, 1.0)
    put(slot, valid=_u(k(), 0, 1) < 0.6, kind=schema.VEHICLE, direction=-1.0, s0=s_onc,
        d0=(lane_b + 0.5) * w, v0=v_onc, v_des=v_onc, obeys_light=False, length=jnp.minimum(veh_len, 6.5))

  # Cross-road traffic. Traffic light scenes: it flows when the ego would meet red, else it waits at
  # its own stop line. Turns: a vehicle the ego must give way to (it crosses or joins the ego's exit).
  for i, slot in enumerate((SLOT_CROSS, SLOT_CROSS2)):
    from_left = (_u(k(), 0, 1) < 0.5) if i == 0 else jnp.bool_(True)
    # Road 1 forward lanes (near side of the junction) travel towards -y, i.e. come from the ego's left.
    direction = jnp.where(from_left, 1.0, -1.0)
    lane1 = jnp.floor(_u(k(), 0, 1) * n1).astype(jnp.int32)
    d1 = jnp.where(from_left, -(lane1 + 0.5) * w1, (lane1 + 0.5) * w1)
    v_c = _u(k(), 7.0, 12.0)
    t_meet = t_cv + _u(k(), -0.8, 0.8) if i == 0 else t_cv + _u(k(), 1.0, 2.0)  # a platoon
    t_meet = jnp.where(turn, _u(k(), 2.5, 5.5) if i == 0 else _u(k(), 4.0, 7.0), t_meet)
    s_meet = len1 / 2 - d_ego  # road-1 arc length where it crosses the ego's lane line (y = d_ego)
    s_flow = s_meet - direction * v_c * (t_meet + t_hist)
    # Waiting before the junction plaza on its own side (road 1's arc length s is at y = len1/2 - s).
    waiting_s = len1 / 2 - (y_c + direction * (0.5 * (nf + nb) * w + JUNCTION_MARGIN + 3.0 + 0.5 * 4.6))
    flows = jnp.where(is_("traffic_light"), red_at_cv, turn)
    present = jnp.where(is_("traffic_light"), jnp.bool_(True), turn & (_u(k(), 0, 1) < 0.6))
    present = present & (jnp.bool_(i == 0) | flows)
    put(slot, valid=present, kind=schema.VEHICLE, road=1, direction=direction,
        s0=jnp.where(flows, s_flow, waiting_s - direction * 7.0 * i), d0=d1,
        v0=jnp.where(flows, v_c, 0.0), v_des=jnp.where(flows, v_c, 0.0), obeys_light=False,
        length=jnp.minimum(veh_len, 5.2))

  # Vulnerable road users: the crossing pedestrian of give_way, else people on the pavement.
  from_right = _u(k(), 0, 1) < 0.6
  kerb_r = -nf * w - 1.2
  kerb_l = nb * w + 1.2
  walk_v = _u(k(), 1.2, 1.6)
  d_start = jnp.where(from_right, kerb_r, kerb_l)
  to_lane = jnp.abs(d_ego - d_start)
  walk_t = t_arrive + _u(k(), -0.7, 0.5) - to_lane / walk_v
  put(SLOT_VRU, valid=is_("give_way") | (_u(k(), 0, 1) < 0.5), kind=schema.PEDESTRIAN,
      s0=jnp.where(is_("give_way"), s_cw + _u(k(), -1.0, 1.0), s0_ego + _u(k(), 5.0, 60.0)),
      d0=jnp.where(is_("give_way"), d_start, jnp.where(from_right, kerb_r - 1.0, kerb_l + 1.0)),
      v0=jnp.where(is_("give_way"), 0.0, _u(k(), 0.8, 1.5)), v_des=0.0,
      direction=jnp.where(_u(k(), 0, 1) < 0.5, 1.0, -1.0),
      length=0.6, width=0.6, height=_u(k(), 1.55, 1.9), obeys_light=False,
      walk_time=jnp.where(is_("give_way"), walk_t, INF), walk_speed=jnp.where(from_right, walk_v, -walk_v),
      walk_end=jnp.where(from_right, kerb_l, kerb_r))
  cyclist = _u(k(), 0, 1) < 0.5
  v_vru2 = jnp.where(cyclist, _u(k(), 3.0, 5.0), _u(k(), 0.8, 1.5))
  put(SLOT_VRU2, valid=_u(k(), 0, 1) < 0.5, kind=jnp.where(cyclist, schema.CYCLIST, schema.PEDESTRIAN),
      s0=s0_ego + _u(k(), -10.0, 70.0), d0=kerb_r - 1.8,
      v0=v_vru2, v_des=jnp.where(cyclist, v_vru2, 0.0), direction=1.0,
      length=jnp.where(cyclist, 1.8, 0.6), width=0.6, height=jnp.where(cyclist, 1.7, 1.75),
      obeys_light=False)

  # Static slots: parked cars in the parking area or by the kerb, cones on the pavement edge.
  for j in range(NUM_STATIC):
    slot = SLOT_STATIC + j
    in_lot = has_parking & (_u(k(), 0, 1) < 0.7)
    cone = ~in_lot & (_u(k(), 0, 1) < 0.5)
    s_st = jnp.where(in_lot, s_park + _u(k(), -8.0, 8.0), s0_ego + _u(k(), 0.0, 80.0))
    d_st = jnp.where(in_lot, parking[1] + _u(k(), -2.5, 2.5), jnp.where(cone, kerb_r + 0.4, kerb_r - 0.8))
    put(slot, valid=(_u(k(), 0, 1) < 0.6) & ~(junction & (s_st > s_j - 20.0)),
        kind=jnp.where(cone, schema.STATIC, schema.VEHICLE), s0=s_st, d0=d_st,
        length=jnp.where(cone, 0.45, 4.5), width=jnp.where(cone, 0.45, 1.9),
        height=jnp.where(cone, 0.75, 1.5), moving=False, obeys_light=False)

  plan = agents.AgentPlan(**p)
  return Scenario(family=family, road=road, route=dense, ego_u0=ego_u0, ego_v0=ego_v0, speed_limit=limit,
                  stop_u=stop_u, stop_s=stop_s,
                  # Lane changes are the answer to a slow leader (overtaking) or free-flow traffic;
                  # in the other families the expert has to brake, yield or turn.
                  lane_change_left=(is_("overtaking") | is_("lane_follow")) & left_ok,
                  lane_change_right=(is_("overtaking") | is_("lane_follow")) & right_ok,
                  command=command, light=light, plan=plan)
