"""Export one scored case (scene + plan) as plain numpy arrays and floats, for independent re-checks.

The PDM Score that DynVLA (seeds/000_4e724676378177d8.txt) reports is computed here with closed-form
JAX geometry; this export lets anyone re-check a score with their own geometry library (shapely,
matplotlib.path, ...). ``export_case(prefix, ...)`` writes ``prefix.npz`` (arrays) and ``prefix.json``
(scores, constants, conventions and a description of every array); ``load_case(prefix)`` reads both.

Frame: the ego frame at t (x forward, y left, rear axle at the origin, heading 0). Times: state i is at
t + 0.1 i s (i = 0 .. 40); logged agent state j at t + 0.1 j s (j = 0 .. T - 1). Polygons are closed
implicitly (last vertex != first). Ragged polygon lists are stored flat: polygon k of ``<name>_points``
is ``points[offsets[k]:offsets[k + 1]]``.

Re-checking recipe (what NAVSIM v1 does with shapely, see ``pdm.py`` for the full rules):
- NON_DRIVABLE at state i: some row of ``ego_corners[i]`` lies in no ``drivable`` polygon; DAC = 0 if
  that holds at any state.
- MULTIPLE_LANES at state i: the corners lie in >= 2 different ``lanes`` polygons (the ``junction``
  polygon counts as one more lane) and no single one holds all four.
- NC: polygon ``ego_corners[i]`` vs ``agent_corners[i, a]`` for valid agents (``nc_overlap``), then the
  at-fault rules with ``states``, ``ego_front_bumper`` and ``agent_stopped``.
- TTC: ``ttc_corners[i, k]`` (the ego box moved by speed * (0, 0.3, 0.6, 0.9)[k] s) vs
  ``agent_corners[i + 3 k]``.
- EP: project ``ego_centres[0]`` and ``ego_centres[-1]`` on the ``route`` polyline (shapely
  ``LineString.project``); raw progress = difference clipped at 0; EP and PDMS from the JSON's formula.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax.metrics import comfort, driving, geometry, pdm, tracking
from dynvla_jax.world import roads, schema

FORMAT_VERSION = 1


@jax.jit
def _score_with_aux(trajectory, ego_state, scene, reference_trajectory):
  traj, ego, invalid = pdm.sanitize(trajectory, ego_state)
  states = tracking.simulate_one(traj, ego)
  ref, ref_ego, _ = pdm.sanitize(reference_trajectory, ego_state)
  ref_states = tracking.simulate_one(ref, ref_ego)
  ref_areas = pdm.ego_areas(ref_states, scene.road)
  ref_nc, _ = pdm.no_at_fault_collision(ref_states, ref_areas, scene)
  ref_dac = 1.0 - jnp.any(ref_areas["non_drivable"]).astype(jnp.float32)
  ref_raw = pdm.raw_progress(ref_areas, scene.route)
  result, aux = pdm.score_states_one(states, scene, ref_nc * ref_dac * ref_raw)
  result = pdm.finalize(result, invalid)
  drive = driving.driving_metrics_one(traj, states, reference_trajectory, scene)
  extra = {"states": states, "reference_states": ref_states, "reference_nc": ref_nc, "reference_dac": ref_dac,
           "reference_raw_progress": ref_raw, "comfort_signals": jnp.stack(
               [comfort.comfort_signals(states)[k] for k in comfort.COMFORT_NAMES]),
           "agent_stopped": pdm.track_stopped(scene)}
  return result, drive, aux, extra


def _flat_polygons(polys: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
  offsets = np.cumsum([0] + [len(p) for p in polys]).astype(np.int64)
  points = np.concatenate(polys, axis=0) if polys else np.zeros((0, 2))
  return points.astype(np.float64), offsets


def export_case(prefix: str | Path, scene: schema.Scene, trajectory, ego_state, reference_trajectory
                ) -> dict[str, Path]:
  """Score one plan on one (unbatched) scene and write ``prefix.npz`` + ``prefix.json``.

  Args:
    prefix: output path without suffix (parent directories are created).
    scene: one ``Scene`` (no batch axis).
    trajectory: [8, 3] candidate plan; ego_state: [5]; reference_trajectory: [8, 3] (the expert's,
      also used as the ground truth of ADE / FDE).

  Returns:
    {"npz": path, "json": path}.
  """
  tracking.check_shape("trajectory", trajectory, (8, 3), ())
  tracking.check_shape("ego_state", ego_state, (tracking.EGO_STATE_DIM,), ())
  tracking.check_shape("reference_trajectory", reference_trajectory, (8, 3), ())
  tracking.check_shape("scene.agent_box", scene.agent_box, (None, None, 5), ())
  f32 = lambda x: jnp.asarray(x, jnp.float32)
  result, drive, aux, extra = jax.device_get(_score_with_aux(f32(trajectory), f32(ego_state), scene,
                                                             f32(reference_trajectory)))
  scene_np = jax.tree.map(np.asarray, scene)
  polys = roads.polygons(scene_np.road)
  drivable_points, drivable_offsets = _flat_polygons(polys["drivable"])
  lane_points, lane_offsets = _flat_polygons([p for _, p in polys["lanes"]])
  states = np.asarray(extra["states"], np.float64)
  speed = np.hypot(states[:, tracking.VX], states[:, tracking.VY])
  steps = np.asarray(pdm.TTC_STEPS)
  shift = speed[:, None] * steps[None] * tracking.DT
  heading = states[:, tracking.HEADING]
  corners = np.asarray(aux["corners"], np.float64)
  direction = np.stack([np.cos(heading), np.sin(heading)], -1)  # [41, 2]
  ttc_corners = corners[:, None] + (shift[..., None] * direction[:, None])[:, :, None]  # [41, 4, 4, 2]
  arrays: dict[str, Any] = {
      "plan": np.asarray(trajectory, np.float64), "ego_state": np.asarray(ego_state, np.float64),
      "reference_plan": np.asarray(reference_trajectory, np.float64),
      "states": states, "reference_states": np.asarray(extra["reference_states"], np.float64),
      "ego_boxes": np.asarray(aux["boxes"], np.float64), "ego_corners": corners,
      "ego_centres": np.asarray(aux["boxes"], np.float64)[:, :2],
      "ego_front_bumper": corners[:, [geometry.FRONT_LEFT, geometry.FRONT_RIGHT]],
      "ttc_corners": ttc_corners,
      "agent_boxes": scene_np.agent_box.astype(np.float64),
      "agent_corners": np.asarray(geometry.box_corners(scene_np.agent_box), np.float64),
      "agent_velocity": scene_np.agent_vel.astype(np.float64), "agent_valid": scene_np.agent_valid,
      "agent_type": scene_np.agent_type, "agent_stopped": np.asarray(extra["agent_stopped"]),
      "route": scene_np.route.astype(np.float64),
      "drivable_points": drivable_points, "drivable_offsets": drivable_offsets,
      "lane_points": lane_points, "lane_offsets": lane_offsets,
      "lane_ids": np.array([i for i, _ in polys["lanes"]], np.int64),
      "junction": (np.zeros((0, 2)) if polys["junction"] is None else polys["junction"]),
      "stop_line": scene_np.road.stop_line.astype(np.float64), "has_stop_line": scene_np.road.has_stop_line,
      "light": scene_np.light,
      "lane_id_of_corner": np.asarray(aux["lane_ids"]), "multiple_lanes": np.asarray(aux["multiple_lanes"]),
      "non_drivable": np.asarray(aux["non_drivable"]), "in_junction": np.asarray(aux["in_junction"]),
      "nc_overlap": np.asarray(aux["nc_overlap"]), "nc_at_fault": np.asarray(aux["nc_at_fault"]),
      "nc_counted": np.asarray(aux["nc_counted"]), "ttc_hit": np.asarray(aux["ttc_hit"]),
      "ttc_infraction": np.asarray(aux["ttc_infraction"]), "ttc_counted": np.asarray(aux["ttc_counted"]),
      "comfort_checks": np.asarray(aux["comfort_checks"]),
      "comfort_signals": np.asarray(extra["comfort_signals"], np.float64),
  }
  scores = {k: (bool(v) if k == "invalid" else float(v)) for k, v in result.to_dict().items()}
  scores.update(reference_nc=float(extra["reference_nc"]), reference_dac=float(extra["reference_dac"]),
                reference_raw_progress=float(extra["reference_raw_progress"]))
  meta = {
      "format_version": FORMAT_VERSION,
      "scores": scores,
      "driving": {k: (bool(v) if k == "light_applicable" else float(v)) for k, v in drive.to_dict().items()},
      "formula": {
          "multiplier": "m = nc * dac",
          "ep": f"p = raw * m for candidate and reference; ep = p / max(p, p_ref) if max > "
                f"{pdm.PROGRESS_DISTANCE_THRESHOLD} m else (0 if m == 0 else 1)",
          "pdms": "nc * dac * (5 ep + 5 ttc + 2 comfort) / 12",
      },
      "constants": {
          "dt_s": tracking.DT, "num_states": tracking.NUM_STATES,
          "ego_length": geometry.EGO_LENGTH, "ego_width": geometry.EGO_WIDTH,
          "ego_rear_axle_to_centre": geometry.EGO_REAR_AXLE_TO_CENTER,
          "ego_wheelbase": geometry.EGO_WHEELBASE,
          "ego_front_length": geometry.EGO_FRONT_LENGTH, "ego_rear_length": geometry.EGO_REAR_LENGTH,
          "ego_stopped_speed": pdm.EGO_STOPPED_SPEED, "track_stopped_speed": pdm.TRACK_STOPPED_SPEED,
          "ttc_stopped_speed": pdm.TTC_STOPPED_SPEED, "ttc_steps": list(pdm.TTC_STEPS),
          "ahead_deg": pdm.AHEAD_DEG, "behind_deg": pdm.BEHIND_DEG,
          "static_collision_score": pdm.STATIC_COLLISION_SCORE,
          "comfort_bounds": {
              "lon_acceleration": [comfort.MIN_LON_ACCEL, comfort.MAX_LON_ACCEL],
              "lat_acceleration": comfort.MAX_ABS_LAT_ACCEL, "jerk": comfort.MAX_ABS_JERK,
              "lon_jerk": comfort.MAX_ABS_LON_JERK, "yaw_rate": comfort.MAX_ABS_YAW_RATE,
              "yaw_acceleration": comfort.MAX_ABS_YAW_ACCEL},
      },
      "layout": {
          "state": list(tracking.STATE_NAMES),
          "corners": ["front_left", "rear_left", "rear_right", "front_right"],
          "box": ["cx", "cy", "heading", "length", "width"], "agent_types": list(schema.AGENT_TYPES),
          "light_states": list(schema.LIGHT_STATES), "comfort_checks": list(comfort.COMFORT_NAMES),
          "lane_id": "road * 16 + (0..7 forward lanes | 8..15 oncoming lanes); the junction polygon is "
                     f"lane {roads.JUNCTION_LANE}, off-road {roads.NO_LANE}",
      },
      "arrays": {k: {"shape": list(np.shape(v)), "dtype": str(np.asarray(v).dtype)}
                 for k, v in arrays.items()},
  }
  prefix = Path(prefix)
  prefix.parent.mkdir(parents=True, exist_ok=True)
  npz, js = prefix.with_suffix(".npz"), prefix.with_suffix(".json")
  np.savez_compressed(npz, **arrays)
  js.write_text(json.dumps(meta, indent=2))
  return {"npz": npz, "json": js}


def load_case(prefix: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
  """(arrays, meta) written by ``export_case``."""
  prefix = Path(prefix)
  with np.load(prefix.with_suffix(".npz")) as data:
    arrays = {k: data[k] for k in data.files}
  return arrays, json.loads(prefix.with_suffix(".json").read_text())


def polygons(arrays: dict[str, np.ndarray], name: str) -> list[np.ndarray]:
  """The ragged polygon list ``name`` ("drivable" or "lane") of an exported case."""
  pts, off = arrays[f"{name}_points"], arrays[f"{name}_offsets"]
  return [pts[off[k]:off[k + 1]] for k in range(len(off) - 1)]
