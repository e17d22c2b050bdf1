"""Animated GIFs of closed-loop routes: camera, BEV and a top-down view with the plan, one row per route.

The closed-loop benchmark (Bench2Drive-style, see ``dynvla_jax.closed_loop``) records, for a few routes,
what the planner saw and what it planned at every replanning step; this module draws those records
with pillow (no plotting stack, so a few hundred frames take seconds).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw

from dynvla_jax.metrics import bench2drive
from dynvla_jax.viz import world as viz
from dynvla_jax.world import boxes as boxes_lib
from dynvla_jax.world import config as wconfig
from dynvla_jax.world import roads
from dynvla_jax.world import schema
from dynvla_jax.world.vehicle import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH

PANEL = 192  # pixels: height of every panel
TOP_DOWN_M = 48.0  # metres shown across the top-down panel
AGENT_RGB = {schema.VEHICLE: (40, 110, 230), schema.PEDESTRIAN: (240, 60, 60), schema.CYCLIST: (160, 60, 200),
             schema.STATIC: (250, 160, 20)}
SHORT = {"collision_pedestrian": "ped", "collision_vehicle": "veh", "collision_static": "static",
         "off_road": "off-road", "red_light": "red", "timeout": "timeout"}


def _to_pixels(pts: np.ndarray, origin: np.ndarray, size: int) -> list[tuple[float, float]]:
  """World points [N, 2] -> top-down pixels (ego forward up, ego left to the left), ego at 3/4 height."""
  c, s = np.cos(origin[2]), np.sin(origin[2])
  dx, dy = pts[:, 0] - origin[0], pts[:, 1] - origin[1]
  x, y = c * dx + s * dy, -s * dx + c * dy
  scale = size / TOP_DOWN_M
  return list(zip((size / 2 - y * scale).tolist(), (0.75 * size - x * scale).tolist()))


def top_down(road_polys: dict, route: np.ndarray, ego_pose: np.ndarray, agent_box: np.ndarray,
             agent_valid: np.ndarray, agent_kind: np.ndarray, plan_world: np.ndarray, light: int,
             stop_line: np.ndarray | None, size: int = PANEL) -> Image.Image:
  """One top-down panel in the ego frame: drivable area, route, agents, the ego and its plan."""
  img = Image.new("RGB", (size, size), (40, 90, 40))
  d = ImageDraw.Draw(img)
  for poly in road_polys["drivable"]:
    d.polygon(_to_pixels(poly, ego_pose, size), fill=(95, 95, 100))
  for _, poly in road_polys["lanes"]:
    d.line(_to_pixels(np.vstack([poly, poly[:1]]), ego_pose, size), fill=(150, 150, 155), width=1)
  if stop_line is not None:
    colour = {1: (60, 220, 80), 2: (240, 210, 40), 3: (240, 40, 40)}.get(int(light), (230, 230, 230))
    d.line(_to_pixels(stop_line, ego_pose, size), fill=colour, width=3)
  d.line(_to_pixels(route[:, :2], ego_pose, size), fill=(60, 200, 90), width=2)
  for a in range(agent_box.shape[0]):
    if agent_valid[a]:
      corners = np.asarray(boxes_lib.corners(agent_box[a]))
      d.polygon(_to_pixels(corners, ego_pose, size), fill=AGENT_RGB.get(int(agent_kind[a]), (0, 0, 0)))
  c, s = np.cos(ego_pose[2]), np.sin(ego_pose[2])
  centre = ego_pose[:2] + EGO_REAR_AXLE_TO_CENTER * np.array([c, s])
  ego_box = np.array([centre[0], centre[1], ego_pose[2], EGO_LENGTH, EGO_WIDTH])
  d.polygon(_to_pixels(np.asarray(boxes_lib.corners(ego_box)), ego_pose, size), fill=(15, 15, 15),
            outline=(255, 255, 255))
  pts = _to_pixels(np.vstack([ego_pose[None, :2], plan_world[:, :2]]), ego_pose, size)
  d.line(pts, fill=(255, 255, 255), width=2)
  for p in pts[1:]:
    d.ellipse([p[0] - 2, p[1] - 2, p[0] + 2, p[1] + 2], fill=(255, 80, 200))
  return img


def _panel(arr: np.ndarray, height: int = PANEL) -> Image.Image:
  img = Image.fromarray(np.ascontiguousarray(arr))
  return img.resize((max(1, round(arr.shape[1] * height / arr.shape[0])), height), Image.NEAREST)


def write_gif(path: str, frames: Sequence[dict], routes: Sequence[dict], title: str, fps: float = 4.0) -> None:
  """Write an animated GIF.

  Args:
    path: output file.
    frames: one dict per replanning step with per-route lists under "camera" [H, W, 3], "bev" [Hb, Wb],
      "ego" [3], "agent_box" [A, 5], "agent_valid" [A], "plan" [8, 3] (world), "light", "counts",
      "done", and the time "t".
    routes: one dict per shown route: "family", "road_polys" (``roads.polygons``), "route" [P, 3],
      "agent_kind" [A], "stop_line" ([2, 2] or None), "outcome" (text).
    title: caption of every frame.
  """
  images = []
  for fr in frames:
    rows = []
    for i, r in enumerate(routes):
      cam = _panel(fr["camera"][i])
      bev = _panel(viz.bev_to_rgb(fr["bev"][i]))
      td = top_down(r["road_polys"], r["route"], fr["ego"][i], fr["agent_box"][i], fr["agent_valid"][i],
                    r["agent_kind"], fr["plan"][i], fr["light"][i], r["stop_line"])
      width = cam.width + bev.width + td.width + 8
      row = Image.new("RGB", (width, PANEL + 16), (20, 20, 20))
      row.paste(cam, (0, 16))
      row.paste(bev, (cam.width + 4, 16))
      row.paste(td, (cam.width + bev.width + 8, 16))
      counts = {SHORT[k]: int(n) for k, n in zip(bench2drive.INFRACTIONS, fr["counts"][i]) if int(n)}
      status = ", ".join(f"{k} {n}" for k, n in counts.items()) or "no infraction"
      if fr["done"][i]:
        status += f" | ended: {r['outcome']}"
      ImageDraw.Draw(row).text((4, 2), f"{r['family']}  t={fr['t']:.1f}s  {status}", fill=(255, 255, 255))
      rows.append(row)
    width = max(r.width for r in rows)
    frame = Image.new("RGB", (width, 16 + sum(r.height for r in rows)), (0, 0, 0))
    ImageDraw.Draw(frame).text((4, 2), title, fill=(255, 255, 0))
    y = 16
    for r in rows:
      frame.paste(r, (0, y))
      y += r.height
    images.append(frame.quantize(colors=255, method=Image.Quantize.MEDIANCUT))
  if not images:
    raise ValueError("write_gif: expected at least one frame, got 0")
  images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)


def route_info(route_np, family: int, outcome: str) -> dict:
  """The static drawing data of one (unbatched, numpy) ``sim.Route``."""
  sc = route_np.scenario
  road = sc.road
  return {"family": wconfig.FAMILIES[int(family)], "road_polys": roads.polygons(road, spacing=2.0),
          "route": np.asarray(sc.route), "agent_kind": np.asarray(sc.plan.kind),
          "stop_line": np.asarray(road.stop_line) if bool(road.has_stop_line) else None, "outcome": outcome}
