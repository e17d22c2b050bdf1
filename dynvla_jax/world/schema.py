"""The data schema every stage reads: one ``Sample`` per scene at time t, frames ``frame_dt`` apart.

All arrays of a batch carry a leading batch axis B (omitted below). Units are SI; angles in radians;
poses are (x, y, heading) with x forward, y left, heading counter-clockwise, and the reference point
of the ego is its rear axle (as in nuPlan / NAVSIM).

Letters: F = k_max + 2 camera frames, G = k_max + 1 BEV frames, H x W image, Hb x Wb BEV grid,
T = 51 logged scene states (t .. t + 5 s at 0.1 s), A agent slots, P route points, L instruction words.

``Sample``
  images       uint8   [F, H, W, 3]  O_{t-1}, O_t, ..., O_{t+k_max}: frame j is at t + (j - 1) * frame_dt
  bev          uint8   [G, Hb, Wb]   BEV_t, ..., BEV_{t+k_max}: frame j is at t + j * frame_dt; classes
                                     in ``BEV_CLASSES``; row i covers ego x in [i, i+1) * bev_forward_m / Hb,
                                     column j covers ego y in bev_lateral_m * (1/2 - [j+1, j] / Wb) (column 0
                                     is the leftmost)
  ego_motion   float32 [F - 1, 3]    (dx, dy, dyaw) from image frame j to j + 1, in frame j's ego coordinates:
                                     ego_motion[0] is t-1 -> t, ego_motion[1 + k] is t+k -> t+k+1 (the
                                     tokenizer's action-regularization target for the pair (O_{t+k}, O_{t+k+1}))
  ego_state    float32 [5]           (vx, vy, ax, ay, yaw_rate) at t in the ego frame at t
  command      int32   []            driving command: 0 left, 1 straight, 2 right, 3 unknown
  instruction  int32   [L]           word ids of the text instruction (``dynvla_jax.world.text``), 0-padded
  trajectory   float32 [8, 3]        ground truth: the expert's poses at t + 0.5 .. t + 4.0 s, ego frame at t
  family       int32   []            index into ``config.FAMILIES``
  scene        Scene                 everything the PDM score needs, in the ego frame at t

``Scene`` (ego frame at t; the log is non-reactive, as in NAVSIM)
  agent_box    float32 [T, A, 5]     (x, y, heading, length, width) of each agent's box centre
  agent_vel    float32 [T, A, 2]     (vx, vy) in the ego frame at t
  agent_valid  bool    [T, A]        slot holds an agent at that state
  agent_type   int32   [A]           ``AGENT_TYPES`` index
  agent_brake  bool    [T, A]        brake lights on
  agent_signal int32   [T, A]        turn indicator: 0 off, 1 left, 2 right
  road         RoadMap               analytic roads, intersection, stop line (``dynvla_jax.world.roads``)
  route        float32 [P, 3]        route centerline (x, y, heading), P points along the route
  light        int32   [T]           the ego's traffic light: 0 none, 1 green, 2 yellow, 3 red
  ego_speed_limit float32 []         m/s
"""

from __future__ import annotations

from flax import struct
import jax

from dynvla_jax.world import roads

BEV_CLASSES: tuple[str, ...] = (
    "non_drivable",
    "drivable",
    "lane_marking",
    "vehicle",
    "pedestrian_cyclist",
    "static_object",
)
NUM_BEV_CLASSES = len(BEV_CLASSES)

AGENT_TYPES: tuple[str, ...] = ("vehicle", "pedestrian", "cyclist", "static")
VEHICLE, PEDESTRIAN, CYCLIST, STATIC = range(4)

COMMANDS: tuple[str, ...] = ("left", "straight", "right", "unknown")
LIGHT_STATES: tuple[str, ...] = ("none", "green", "yellow", "red")


@struct.dataclass
class Scene:
  agent_box: jax.Array
  agent_vel: jax.Array
  agent_valid: jax.Array
  agent_type: jax.Array
  agent_brake: jax.Array
  agent_signal: jax.Array
  road: roads.RoadMap
  route: jax.Array
  light: jax.Array
  ego_speed_limit: jax.Array


@struct.dataclass
class Sample:
  images: jax.Array
  bev: jax.Array
  ego_motion: jax.Array
  ego_state: jax.Array
  command: jax.Array
  instruction: jax.Array
  trajectory: jax.Array
  family: jax.Array
  scene: Scene
