"""NAVSIM v1 PDM Score (the navtest PDMS) of planned trajectories on the synthetic world, in JAX.

DynVLA (seeds/000_4e724676378177d8.txt, Sec. 4 and Appendix A) reports PDMS on NAVSIM and uses it as
the GRPO reward (r = PDMS + format). This module re-implements NAVSIM v1's ``PDMScorer`` on the
world's analytic roads and logged (non-reactive) agents, vectorized over trajectories and scenes so the
RFT stage scores every group rollout inside its compiled step. Definitions follow
``navsim/planning/simulation/planner/pdm_planner/scoring/pdm_scorer.py`` (v1); the constants are
the ones listed in ../shared/reference/METRICS.md section 2.

Per simulated state (41, 0.1 s apart, ``tracking.simulate``):

- ego areas: MULTIPLE_LANES (the box corners lie in more than one lane -- the junction counts as one
  lane, standing in for nuPlan's lane connectors -- and no lane holds all four), NON_DRIVABLE (a corner
  off ``roads.drivable``); the rear axle in the junction stands in for nuPlan's INTERSECTION layer.
- NC: ego box vs. every valid agent box at the same time. Classified in NAVSIM's order: ego speed
  <= 0.05 m/s: not at fault; track stopped (STATIC objects always; agents whose speed at their first
  logged state is <= 0.05 m/s -- NAVSIM reads the velocity from ``unique_objects``, which holds each
  track's first appearance): at fault; object behind (angle between ego heading and the rear-axle ->
  object-centre vector > 150 deg): not at fault; front-bumper segment hits the object: at fault;
  otherwise lateral: at fault iff MULTIPLE_LANES or NON_DRIVABLE. An at-fault hit scores 0 for
  vehicles, pedestrians and cyclists, 0.5 for static objects (minimum over hits); an object in a
  not-at-fault collision is ignored at all later states.
- DAC: 0 if NON_DRIVABLE at any state.
- TTC: for every state with speed >= 5e-3 m/s and every delta in {0, 0.3, 0.6, 0.9} s, the ego box
  moved by speed * delta along its heading vs. the agents at that later time. Infraction if the object
  is ahead (< 30 deg) or if the ego is MULTIPLE_LANES / NON_DRIVABLE / in the junction and the object
  is not behind (<= 150 deg); otherwise the object is ignored from then on (state-major order).
- Comfort: ``comfort.comfort`` (six Savitzky-Golay bounds).
- EP: raw progress = arc length along the route centerline between the projections of the first and
  last ego box centres, clipped >= 0. With m = NC * DAC and p = raw * m for the reference (the expert's
  plan, simulated the same way) and the candidate: EP = p / max(p_ref, p) if that max exceeds 5 m, else
  1 (0 where m = 0).
- PDMS = NC * DAC * (5 EP + 5 TTC + 2 C) / 12.

Differences from NAVSIM, forced by the data: the EP reference is the world expert's plan (NAVSIM:
the PDM-Closed planner's, both simulated the same way); no traffic-light objects (NAVSIM ignores them in
NC and TTC anyway; light compliance is reported beside PDMS by ``driving.py``); no driving-direction
compliance (weight 0 in NAVSIM v1's PDMS); the current steering angle is inferred (``tracking``).

Bad input: a trajectory with a non-finite or absurd (|x|, |y|, |heading| > 1e4) entry, or a non-finite
ego state, is replaced by standing still before simulation and gets every sub-score 0 and
``invalid = True``; any non-finite score that would still come out is zeroed and flagged the same way.
Wrong shapes raise ValueError (checked before jit).
"""

from __future__ import annotations

from typing import Any

from flax import struct
import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax.metrics import comfort as comfort_lib
from dynvla_jax.metrics import geometry, tracking
from dynvla_jax.world import roads, schema
from dynvla_jax.world.config import TRAJ_LEN

# NAVSIM PDMScorerConfig / collision utils.
EGO_STOPPED_SPEED = 5e-2  # m/s, get_collision_type: ego stopped
TRACK_STOPPED_SPEED = 5e-2  # m/s, nuPlan is_track_stopped
TTC_STOPPED_SPEED = 5e-3  # m/s, PDMScorerConfig.stopped_speed_threshold
AHEAD_DEG = 30.0  # is_agent_ahead: angle to the object below this
BEHIND_DEG = 150.0  # is_agent_behind: angle above this
TTC_STEPS = (0, 3, 6, 9)  # projection deltas in 0.1 s steps (0, 0.3, 0.6, 0.9 s)
PROGRESS_DISTANCE_THRESHOLD = 5.0  # m
PROGRESS_WEIGHT, TTC_WEIGHT, COMFORT_WEIGHT = 5.0, 5.0, 2.0
STATIC_COLLISION_SCORE = 0.5
MAX_ABS_POSE = 1e4  # m or rad: larger plan entries are treated as invalid

MIN_SCENE_STEPS = tracking.NUM_STATES + max(TTC_STEPS)  # 50 logged states needed (t .. t + 4.9 s)


@struct.dataclass
class PDMResult:
  """Per-scene sub-scores (each [...]; float32 unless noted). ``to_dict`` gives plain fields."""

  nc: jax.Array  # no at-fault collision, {0, 0.5, 1}
  dac: jax.Array  # drivable area compliance, {0, 1}
  ttc: jax.Array  # time to collision within bound, {0, 1}
  comfort: jax.Array  # {0, 1}
  ep: jax.Array  # ego progress, [0, 1]
  pdms: jax.Array  # NC * DAC * (5 EP + 5 TTC + 2 C) / 12
  progress: jax.Array  # raw progress along the route, m (>= 0)
  invalid: jax.Array  # bool: non-finite / absurd input, scored 0

  def to_dict(self) -> dict[str, jax.Array]:
    return {k: getattr(self, k) for k in ("nc", "dac", "ttc", "comfort", "ep", "pdms", "progress", "invalid")}


# ------------------------------------------------------------------------------------------------
# Per-scene building blocks (unbatched: states [41, S], scene without a batch axis).


def ego_areas(states: jax.Array, road: roads.RoadMap) -> dict[str, Any]:
  """Ego boxes, corners and NAVSIM's ego-area flags per state: boxes [41, 5], frame (``BoxFrame`` [41]),
  corners [41, 4, 2], lane_ids [41, 4], multiple_lanes / non_drivable / in_junction [41] bool."""
  heading = states[:, tracking.HEADING]
  c, s = jnp.cos(heading), jnp.sin(heading)
  frame = geometry.BoxFrame(states[:, 0] + geometry.EGO_REAR_AXLE_TO_CENTER * c,
                            states[:, 1] + geometry.EGO_REAR_AXLE_TO_CENTER * s, c, s,
                            geometry.EGO_HALF_LENGTH, geometry.EGO_HALF_WIDTH)
  boxes = jnp.stack([frame.cx, frame.cy, heading, jnp.full_like(c, geometry.EGO_LENGTH),
                     jnp.full_like(c, geometry.EGO_WIDTH)], -1)
  corners = geometry.frame_corners(frame)
  ids = roads.lane_id(road, corners)  # [41, 4]; NO_LANE off-road, JUNCTION_LANE in the junction
  on = ids != roads.NO_LANE
  distinct = (ids[:, :, None] != ids[:, None, :]) & on[:, :, None] & on[:, None, :]
  return {
      "boxes": boxes,
      "frame": frame,
      "corners": corners,
      "lane_ids": ids,
      # >= 2 distinct lanes among the corners <=> > 1 lane holds a corner and none holds all four.
      "multiple_lanes": jnp.any(distinct, axis=(1, 2)),
      "non_drivable": jnp.any(~on, axis=1),
      "in_junction": roads.in_junction(road, states[:, :2]),
  }


def track_stopped(scene: schema.Scene) -> jax.Array:
  """[A] NAVSIM's is_track_stopped on each track's first appearance (static objects always)."""
  first = jnp.argmax(scene.agent_valid, axis=0)  # [A]
  vel = jnp.take_along_axis(scene.agent_vel, first[None, :, None], axis=0)[0]  # [A, 2]
  return (scene.agent_type == schema.STATIC) | (jnp.hypot(vel[:, 0], vel[:, 1]) <= TRACK_STOPPED_SPEED)


def _first_event_counts(event: jax.Array, counts: jax.Array, axis: int) -> jax.Array:
  """Whether the first ``event`` along ``axis`` (in index order) is one that ``counts``.

  Encodes each event as 2 * index + (0 if it counts else 1) and takes one min, so the (expensive)
  event masks feed a single reduction instead of being recomputed for several consumers.
  """
  n = event.shape[axis]
  iota = jax.lax.broadcasted_iota(jnp.int32, event.shape, axis)
  code = jnp.where(event, 2 * iota + jnp.where(counts, 0, 1), 2 * n + 1)
  first = jnp.min(code, axis=axis)
  return (first < 2 * n) & (first % 2 == 0)


def _expand(frame: geometry.BoxFrame, *axes: int) -> geometry.BoxFrame:
  """Insert singleton axes into the array fields of a frame (scalars stay scalars)."""
  ex = lambda x: jnp.expand_dims(x, axes) if jnp.ndim(x) else x
  return geometry.BoxFrame(*(ex(f) for f in frame))


def no_at_fault_collision(states: jax.Array, areas: dict[str, Any], scene: schema.Scene
                          ) -> tuple[jax.Array, dict[str, jax.Array]]:
  """NC [] and diagnostics: nc_overlap, nc_at_fault [41, A]; nc_counted [A] (the object's first
  collision is at fault)."""
  n = states.shape[0]
  agents = geometry.box_frame(scene.agent_box[:n])  # [41, A]
  ego = _expand(areas["frame"], 1)  # [41, 1]
  overlap = geometry.frames_intersect(ego, agents) & scene.agent_valid[:n]
  corners = areas["corners"]
  front = geometry.segment_intersects_frame(corners[:, None, geometry.FRONT_LEFT],
                                            corners[:, None, geometry.FRONT_RIGHT], agents)
  ego_stopped = jnp.hypot(states[:, tracking.VX], states[:, tracking.VY]) <= EGO_STOPPED_SPEED
  _, behind = geometry.ahead_behind(states[:, None, 0], states[:, None, 1], ego.c, ego.s, agents.cx,
                                    agents.cy, AHEAD_DEG, BEHIND_DEG)
  lateral_fault = (areas["multiple_lanes"] | areas["non_drivable"])[:, None]
  at_fault = ~ego_stopped[:, None] & (track_stopped(scene)[None]
                                      | (~behind & (front | lateral_fault)))
  # An object counts iff its first collision is at fault: a not-at-fault one puts it on the ignore list
  # before any later at-fault one. One reduction finds every object's first event and its kind.
  counted_agent = _first_event_counts(overlap, at_fault, axis=0)  # [A]
  penalty = jnp.where(scene.agent_type == schema.STATIC, STATIC_COLLISION_SCORE, 0.0)
  nc = jnp.min(jnp.where(counted_agent, penalty, 1.0), initial=1.0)
  return nc, {"nc_overlap": overlap, "nc_at_fault": at_fault, "nc_counted": counted_agent}


def time_to_collision(states: jax.Array, areas: dict[str, Any], scene: schema.Scene
                      ) -> tuple[jax.Array, dict[str, jax.Array]]:
  """TTC [] and diagnostics: ttc_hit, ttc_infraction [41, 4, A]; ttc_counted [A] (the object's first hit
  is an infraction)."""
  n = states.shape[0]
  steps = np.asarray(TTC_STEPS)
  speed = jnp.hypot(states[:, tracking.VX], states[:, tracking.VY])
  ego = areas["frame"]
  shift = speed[:, None] * (steps * tracking.DT)[None]  # [41, 4] m along the heading
  moved = geometry.BoxFrame((ego.cx[:, None] + shift * ego.c[:, None])[..., None],
                            (ego.cy[:, None] + shift * ego.s[:, None])[..., None],
                            ego.c[:, None, None], ego.s[:, None, None], ego.hl, ego.hw)  # [41, 4, 1]
  times = np.arange(n)[:, None] + steps[None]  # [41, 4] <= 49
  agents = geometry.BoxFrame(*(f[times] for f in geometry.box_frame(scene.agent_box)))  # [41, 4, A]
  hit = geometry.frames_intersect(moved, agents) & scene.agent_valid[times]
  hit = hit & (speed >= TTC_STOPPED_SPEED)[:, None, None]
  ahead, behind = geometry.ahead_behind(states[:, None, None, 0], states[:, None, None, 1], moved.c, moved.s,
                                        agents.cx, agents.cy, AHEAD_DEG, BEHIND_DEG)
  risky_area = areas["multiple_lanes"] | areas["non_drivable"] | areas["in_junction"]
  infraction = ahead | (risky_area[:, None, None] & ~behind)
  a = hit.shape[-1]
  # NAVSIM loops state-major, then delta; an object is ignored after its first non-infraction hit, so
  # it counts iff its first hit in that order is an infraction.
  flat = lambda x: x.reshape(n * steps.size, a)
  counted_agent = _first_event_counts(flat(hit), flat(infraction), 0)
  ttc = jnp.where(jnp.any(counted_agent), 0.0, 1.0).astype(jnp.float32)
  return ttc, {"ttc_hit": hit, "ttc_infraction": infraction, "ttc_counted": counted_agent}


def raw_progress(areas: dict[str, jax.Array], route: jax.Array) -> jax.Array:
  """Progress [] in m along the route centerline [P, >= 2] of the ego box centre, clipped >= 0."""
  centres = areas["boxes"][jnp.array([0, -1]), :2]
  s = geometry.project_on_polyline(centres, route[:, :2])
  return jnp.maximum(s[1] - s[0], 0.0)


def _weighted_progress(states: jax.Array, scene: schema.Scene) -> jax.Array:
  """NC * DAC * raw progress [] of simulated states (what EP normalizes by)."""
  areas = ego_areas(states, scene.road)
  nc, _ = no_at_fault_collision(states, areas, scene)
  dac = 1.0 - jnp.any(areas["non_drivable"]).astype(jnp.float32)
  return nc * dac * raw_progress(areas, scene.route)


def score_states_one(states: jax.Array, scene: schema.Scene, reference_progress: jax.Array
                     ) -> tuple[PDMResult, dict[str, Any]]:
  """Score one simulated trajectory [41, S] on one scene (unbatched), with diagnostics.

  ``reference_progress`` is the reference's NC * DAC * raw progress (``reference_progress_one``).
  """
  areas = ego_areas(states, scene.road)
  nc, nc_aux = no_at_fault_collision(states, areas, scene)
  dac = 1.0 - jnp.any(areas["non_drivable"]).astype(jnp.float32)
  ttc, ttc_aux = time_to_collision(states, areas, scene)
  checks = comfort_lib.comfort_checks(states)
  c = jnp.all(checks).astype(jnp.float32)
  progress = raw_progress(areas, scene.route)
  m = nc * dac
  p = progress * m
  best = jnp.maximum(p, reference_progress)
  ep = jnp.where(best > PROGRESS_DISTANCE_THRESHOLD, p / jnp.where(best > 0, best, 1.0),
                 jnp.where(m == 0.0, 0.0, 1.0))
  pdms = m * (PROGRESS_WEIGHT * ep + TTC_WEIGHT * ttc + COMFORT_WEIGHT * c) / (
      PROGRESS_WEIGHT + TTC_WEIGHT + COMFORT_WEIGHT)
  result = PDMResult(nc=nc, dac=dac, ttc=ttc, comfort=c, ep=ep, pdms=pdms, progress=progress,
                     invalid=jnp.zeros((), bool))
  aux = {**areas, **nc_aux, **ttc_aux, "comfort_checks": checks}
  return result, aux


def finalize(result: PDMResult, invalid: jax.Array) -> PDMResult:
  """Zero every sub-score of invalid inputs (and of anything that still came out non-finite)."""
  fields = result.to_dict()
  bad = invalid | ~jnp.isfinite(fields["pdms"])
  for k in ("nc", "dac", "ttc", "comfort", "ep", "pdms", "progress"):
    bad = bad | ~jnp.isfinite(fields[k])
  out = {k: jnp.where(bad, 0.0, fields[k]) for k in ("nc", "dac", "ttc", "comfort", "ep", "pdms", "progress")}
  return PDMResult(**out, invalid=bad)


def sanitize(trajectory: jax.Array, ego_state: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
  """(trajectory, ego_state, invalid []) for one plan [8, 3]: invalid inputs become standing still."""
  bad_traj = ~jnp.all(jnp.isfinite(trajectory)) | jnp.any(jnp.abs(trajectory) > MAX_ABS_POSE)
  bad_ego = ~jnp.all(jnp.isfinite(ego_state))
  traj = jnp.where(bad_traj | bad_ego, 0.0, trajectory)
  ego = jnp.where(bad_ego, 0.0, ego_state)
  return traj, ego, bad_traj | bad_ego


def reference_progress_one(reference_trajectory: jax.Array, ego_state: jax.Array, scene: schema.Scene
                           ) -> jax.Array:
  """NC * DAC * raw progress [] of the simulated reference plan [8, 3] on one scene."""
  ref, ego, _ = sanitize(reference_trajectory, ego_state)
  return _weighted_progress(tracking.simulate_one(ref, ego), scene)


def pdm_score_one(trajectory: jax.Array, ego_state: jax.Array, scene: schema.Scene,
                  reference_trajectory: jax.Array) -> tuple[PDMResult, jax.Array]:
  """(PDMResult, simulated states [41, S]) of one plan on one scene (unbatched, no shape checks)."""
  traj, ego, invalid = sanitize(trajectory, ego_state)
  states = tracking.simulate_one(traj, ego)
  ref_p = reference_progress_one(reference_trajectory, ego_state, scene)
  result, _ = score_states_one(states, scene, ref_p)
  return finalize(result, invalid), states


def pdm_score_group_one(trajectories: jax.Array, ego_state: jax.Array, scene: schema.Scene,
                        reference_trajectory: jax.Array) -> tuple[PDMResult, jax.Array]:
  """(PDMResult [G], states [G, 41, S]) of G plans [G, 8, 3] on one scene; the reference is simulated
  once for the group."""
  ref_p = reference_progress_one(reference_trajectory, ego_state, scene)

  def one(traj):
    t, ego, invalid = sanitize(traj, ego_state)
    states = tracking.simulate_one(t, ego)
    result, _ = score_states_one(states, scene, ref_p)
    return finalize(result, invalid), states

  return jax.vmap(one)(trajectories)


# ------------------------------------------------------------------------------------------------
# Batched, shape-checked public API.


def _check_scene(scene: schema.Scene, batch: tuple[int, ...]) -> None:
  t = scene.agent_box.shape[len(batch)] if scene.agent_box.ndim > len(batch) else 0
  tracking.check_shape("scene.agent_box", scene.agent_box, (None, None, 5), batch)
  if t < MIN_SCENE_STEPS:
    raise ValueError(f"scene.agent_box: expected at least {MIN_SCENE_STEPS} logged states (t .. t + 4.9 s) "
                     f"on axis {len(batch)}, got shape {list(scene.agent_box.shape)}")
  a = scene.agent_box.shape[-2]
  tracking.check_shape("scene.agent_vel", scene.agent_vel, (t, a, 2), batch)
  tracking.check_shape("scene.agent_valid", scene.agent_valid, (t, a), batch)
  tracking.check_shape("scene.agent_type", scene.agent_type, (a,), batch)
  tracking.check_shape("scene.route", scene.route, (None, 3), batch)
  tracking.check_shape("scene.light", scene.light, (t,), batch)
  tracking.check_shape("scene.road.pose", scene.road.pose, (roads.MAX_ROADS, 3), batch)
  if scene.route.shape[-2] < 2:
    raise ValueError(f"scene.route: expected at least 2 points, got shape {list(scene.route.shape)}")


def _flatten(tree, batch: tuple[int, ...]):
  nb = len(batch)
  return jax.tree.map(lambda x: jnp.reshape(x, (-1,) + tuple(x.shape[nb:])), tree)


def _unflatten(tree, batch: tuple[int, ...]):
  return jax.tree.map(lambda x: jnp.reshape(x, tuple(batch) + tuple(x.shape[1:])), tree)


@jax.jit
def _score_states_flat(states, scene, reference_progress):
  return jax.vmap(lambda s, sc, r: finalize(score_states_one(s, sc, r)[0], ~jnp.all(jnp.isfinite(s))))(
      states, scene, reference_progress)


@jax.jit
def _reference_progress_flat(reference_trajectory, ego_state, scene):
  return jax.vmap(reference_progress_one)(reference_trajectory, ego_state, scene)


@jax.jit
def _pdm_score_flat(trajectory, ego_state, scene, reference_trajectory):
  return jax.vmap(pdm_score_one)(trajectory, ego_state, scene, reference_trajectory)


@jax.jit
def _pdm_score_group_flat(trajectories, ego_state, scene, reference_trajectory):
  return jax.vmap(pdm_score_group_one)(trajectories, ego_state, scene, reference_trajectory)


def reference_progress(reference_trajectory: jax.Array, ego_state: jax.Array, scene: schema.Scene
                       ) -> jax.Array:
  """NC * DAC * raw progress [...] of reference plans [..., 8, 3] (the EP normalizer of ``score_states``)."""
  batch = tracking.check_shape("reference_trajectory", reference_trajectory, (TRAJ_LEN, 3))
  tracking.check_shape("ego_state", ego_state, (tracking.EGO_STATE_DIM,), batch)
  _check_scene(scene, batch)
  f32 = lambda x, tail: jnp.reshape(jnp.asarray(x, jnp.float32), (-1,) + tail)
  out = _reference_progress_flat(f32(reference_trajectory, (TRAJ_LEN, 3)),
                                 f32(ego_state, (tracking.EGO_STATE_DIM,)), _flatten(scene, batch))
  return jnp.reshape(out, batch)


def score_states(states: jax.Array, scene: schema.Scene, reference_progress: jax.Array) -> PDMResult:
  """PDM sub-scores of already simulated states.

  Args:
    states: [..., 41, 11] simulated ego states (``tracking.simulate``) in the scene's frame.
    scene: ``Scene`` with the same leading shape.
    reference_progress: [...] the reference planner's NC * DAC * raw progress in m
      (``reference_progress``); EP is relative to max(this, the candidate's).

  Returns:
    ``PDMResult`` with fields of shape [...]. Non-finite states are flagged invalid and scored 0.
  """
  batch = tracking.check_shape("states", states, (tracking.NUM_STATES, tracking.STATE_DIM))
  _check_scene(scene, batch)
  tracking.check_shape("reference_progress", reference_progress, (), batch)
  f32 = lambda x, tail: jnp.reshape(jnp.asarray(x, jnp.float32), (-1,) + tail)
  flat = _score_states_flat(f32(states, (tracking.NUM_STATES, tracking.STATE_DIM)), _flatten(scene, batch),
                            f32(reference_progress, ()))
  return _unflatten(flat, batch)


def pdm_score(trajectory: jax.Array, ego_state: jax.Array, scene: schema.Scene,
              reference_trajectory: jax.Array, *, return_states: bool = False):
  """PDM Score of one plan per scene.

  Args:
    trajectory: [..., 8, 3] candidate rear-axle poses (x, y, heading) at 0.5 .. 4.0 s, ego frame at t.
    ego_state: [..., 5] ``Sample.ego_state``.
    scene: ``Scene`` with the same leading shape.
    reference_trajectory: [..., 8, 3] the reference plan (the expert's, ``Sample.trajectory``),
      simulated the same way; it sets EP's normalizer.
    return_states: also return the simulated candidate states [..., 41, 11].

  Returns:
    ``PDMResult`` [...] (and the states if asked).
  """
  batch = tracking.check_shape("trajectory", trajectory, (TRAJ_LEN, 3))
  tracking.check_shape("ego_state", ego_state, (tracking.EGO_STATE_DIM,), batch)
  tracking.check_shape("reference_trajectory", reference_trajectory, (TRAJ_LEN, 3), batch)
  _check_scene(scene, batch)
  f32 = lambda x, tail: jnp.reshape(jnp.asarray(x, jnp.float32), (-1,) + tail)
  result, states = _pdm_score_flat(f32(trajectory, (TRAJ_LEN, 3)), f32(ego_state, (tracking.EGO_STATE_DIM,)),
                                   _flatten(scene, batch), f32(reference_trajectory, (TRAJ_LEN, 3)))
  result, states = _unflatten(result, batch), _unflatten(states, batch)
  return (result, states) if return_states else result


def pdm_score_group(trajectories: jax.Array, ego_state: jax.Array, scene: schema.Scene,
                    reference_trajectory: jax.Array, *, return_states: bool = False):
  """PDM Score of G plans per scene (GRPO groups), simulating each scene's reference once.

  Args:
    trajectories: [B, G, 8, 3] candidate plans, G per scene.
    ego_state: [B, 5]; scene: ``Scene`` with leading shape [B]; reference_trajectory: [B, 8, 3].
    return_states: also return the simulated states [B, G, 41, 11].

  Returns:
    ``PDMResult`` [B, G] (and the states if asked).
  """
  tracking.check_shape("trajectories", trajectories, (None, None, TRAJ_LEN, 3), ())
  b = trajectories.shape[0]
  tracking.check_shape("ego_state", ego_state, (tracking.EGO_STATE_DIM,), (b,))
  tracking.check_shape("reference_trajectory", reference_trajectory, (TRAJ_LEN, 3), (b,))
  _check_scene(scene, (b,))
  f32 = lambda x: jnp.asarray(x, jnp.float32)
  result, states = _pdm_score_group_flat(f32(trajectories), f32(ego_state), scene, f32(reference_trajectory))
  return (result, states) if return_states else result
