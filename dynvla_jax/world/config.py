"""Configuration of the procedural driving world: typed, frozen, validated, with named presets.

The world is the project's default dataset and benchmark (it stands in for NAVSIM, which cannot be
downloaded here). Everything the later stages read is sized by one ``WorldConfig``: camera and BEV
resolution, the number of future frames (K_max, the paper's horizon ablation goes up to 4), frame
spacing (1 s in the paper), and the split sizes of the synthetic navtest.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from dynvla_jax import checks

# Scenario families: each is a labelled ability in the spirit of Bench2Drive. The order is part of the
# data format (``Sample.family`` stores the index), so only ever append.
FAMILIES: tuple[str, ...] = (
    "lane_follow",  # straight or curved multi-lane road, free-flowing traffic
    "emergency_brake",  # the leader brakes hard; brake lights are on from the first frames
    "overtaking",  # slow leader, free adjacent lane
    "cut_in",  # an agent in the adjacent lane signals, then cuts in ahead of the ego
    "give_way",  # a pedestrian waits at a zebra crossing, then crosses
    "traffic_light",  # straight through a 4-way intersection; red, yellow or green light
    "turn_left",  # left turn at a T-junction
    "turn_right",  # right turn at a T-junction
)

SPLITS: tuple[str, ...] = ("train", "val", "test")

# Fixed physical constants of the world (not preset-dependent).
SIM_DT = 0.1  # s; the world, the expert and the PDM score all run at 10 Hz, as nuPlan/NAVSIM do
TRAJ_LEN = 8  # poses in a planned / ground-truth trajectory (NAVSIM: 8 poses at 0.5 s = 4 s)
TRAJ_DT = 0.5  # s between trajectory poses
SCENE_HORIZON = 5.0  # s of logged agent future the PDM score reads (t .. t + 5 s)


_check = checks.checker("WorldConfig")


@dataclasses.dataclass(frozen=True)
class WorldConfig:
  """All knobs of the world. Field units are SI (m, s, degrees where named)."""

  # Front camera.
  image_height: int = 64  # pixels
  image_width: int = 128  # pixels
  camera_hfov_deg: float = 90.0  # horizontal field of view
  camera_height: float = 1.6  # m above the ground
  camera_forward: float = 1.8  # m ahead of the rear axle (ego state reference point)
  camera_pitch_deg: float = 3.0  # downward pitch
  # Front-view BEV: an ego-centric semantic grid of the area ahead of the rear axle.
  bev_height: int = 64  # cells along the ego x axis (forward)
  bev_width: int = 64  # cells along the ego y axis (left)
  bev_forward_m: float = 48.0  # the grid covers x in [0, bev_forward_m)
  bev_lateral_m: float = 48.0  # and y in [-bev_lateral_m / 2, bev_lateral_m / 2)
  # Clip layout.
  k_max: int = 4  # future frames: images O_{t-1} .. O_{t+k_max}, BEV_t .. BEV_{t+k_max}
  frame_dt: float = 1.0  # s between consecutive frames
  # Scene content.
  max_agents: int = 12  # agent slots per scene (vehicles, pedestrians, cyclists, static objects)
  route_points: int = 128  # samples of the route centerline polyline
  families: tuple[str, ...] = FAMILIES  # families generated (family of sample i: families[i % len])
  # Data.
  seed: int = 0  # base seed of all splits
  num_train: int = 4096  # samples per split (the train split may be read past this: it is unbounded)
  num_val: int = 256
  num_test: int = 1024  # the synthetic navtest; >= 1000 and balanced across families at `small`
  gen_batch: int = 64  # scenes generated per compiled call

  def __post_init__(self):
    for f in ("image_height", "image_width", "bev_height", "bev_width"):
      v = getattr(self, f)
      _check(isinstance(v, int) and 8 <= v <= 4096, f, "an int in [8, 4096]", v)
    _check(self.image_height % 8 == 0 and self.image_width % 8 == 0, "image_height/image_width",
           "multiples of 8 (ViT patches)", (self.image_height, self.image_width))
    _check(10.0 <= self.camera_hfov_deg <= 150.0, "camera_hfov_deg", "a float in [10, 150]",
           self.camera_hfov_deg)
    _check(0.3 <= self.camera_height <= 5.0, "camera_height", "a float in [0.3, 5]", self.camera_height)
    _check(-1.0 <= self.camera_forward <= 4.0, "camera_forward", "a float in [-1, 4]", self.camera_forward)
    _check(-10.0 <= self.camera_pitch_deg <= 30.0, "camera_pitch_deg", "a float in [-10, 30]",
           self.camera_pitch_deg)
    _check(4.0 <= self.bev_forward_m <= 200.0, "bev_forward_m", "a float in [4, 200]", self.bev_forward_m)
    _check(4.0 <= self.bev_lateral_m <= 200.0, "bev_lateral_m", "a float in [4, 200]", self.bev_lateral_m)
    _check(isinstance(self.k_max, int) and 1 <= self.k_max <= 8, "k_max", "an int in [1, 8]", self.k_max)
    _check(0.1 <= self.frame_dt <= 2.0 and _is_multiple(self.frame_dt, SIM_DT), "frame_dt",
           f"a multiple of {SIM_DT} s in [0.1, 2.0]", self.frame_dt)
    _check(isinstance(self.max_agents, int) and 10 <= self.max_agents <= 64, "max_agents",
           "an int in [10, 64] (the scenario layout uses 10 slots)", self.max_agents)
    _check(isinstance(self.route_points, int) and 16 <= self.route_points <= 1024, "route_points",
           "an int in [16, 1024]", self.route_points)
    _check(isinstance(self.families, tuple) and len(self.families) > 0
           and len(set(self.families)) == len(self.families), "families",
           f"a non-empty tuple of distinct names from {FAMILIES}", self.families)
    for fam in self.families:
      _check(fam in FAMILIES, "families", f"names from {FAMILIES}", fam)
    for f in ("num_train", "num_val", "num_test"):
      v = getattr(self, f)
      _check(isinstance(v, int) and v >= 1, f, "an int >= 1", v)
    _check(isinstance(self.gen_batch, int) and 1 <= self.gen_batch <= 4096, "gen_batch",
           "an int in [1, 4096]", self.gen_batch)
    _check(isinstance(self.seed, int) and 0 <= self.seed < 2**31, "seed", "an int in [0, 2**31)", self.seed)

  # Derived sizes ------------------------------------------------------------------------------------
  @property
  def num_images(self) -> int:
    """Camera frames per sample: O_{t-1}, O_t, ..., O_{t+k_max}."""
    return self.k_max + 2

  @property
  def num_bev(self) -> int:
    """BEV frames per sample: BEV_t, ..., BEV_{t+k_max}."""
    return self.k_max + 1

  @property
  def steps_per_frame(self) -> int:
    return int(round(self.frame_dt / SIM_DT))

  @property
  def scene_steps(self) -> int:
    """States in the logged scene future t .. t + SCENE_HORIZON (51 at 10 Hz)."""
    return int(round(SCENE_HORIZON / SIM_DT)) + 1

  @property
  def future_steps(self) -> int:
    """Simulated steps after t: enough for the scene log and for the last future frame."""
    return max(self.scene_steps - 1, self.k_max * self.steps_per_frame)

  @property
  def history_steps(self) -> int:
    """Simulated steps before t (the frame O_{t-1})."""
    return self.steps_per_frame

  def split_size(self, split: str) -> int:
    check_split(split)
    return {"train": self.num_train, "val": self.num_val, "test": self.num_test}[split]

  def replace(self, **overrides: Any) -> "WorldConfig":
    """A copy with some fields changed; an unknown field is a ValueError naming the valid ones."""
    valid = {f.name for f in dataclasses.fields(self)}
    unknown = sorted(set(overrides) - valid)
    if unknown:
      raise ValueError(f"unknown WorldConfig field(s) {unknown}; valid fields: {sorted(valid)}")
    return dataclasses.replace(self, **overrides)

  def to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)


def _is_multiple(x: float, step: float) -> bool:
  return math.isclose(round(x / step) * step, x, abs_tol=1e-9)


def check_split(split: str) -> None:
  if split not in SPLITS:
    raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")


_PRESETS: dict[str, WorldConfig] = {
    # Unit tests: seconds on CPU.
    "tiny": WorldConfig(image_height=32, image_width=64, bev_height=32, bev_width=32,
                        num_train=512, num_val=64, num_test=64, gen_batch=32),
    # The CPU demo: every stage of the pipeline on 2 cores.
    "small": WorldConfig(),
    # One GPU.
    "base": WorldConfig(image_height=128, image_width=256, bev_height=128, bev_width=128,
                        num_train=65536, num_val=1024, num_test=2048, gen_batch=128),
    # The paper's resolution regime (NAVSIM front camera, downsampled).
    "paper": WorldConfig(image_height=256, image_width=512, bev_height=256, bev_width=256,
                         num_train=262144, num_val=2048, num_test=4096, gen_batch=64),
}
PRESETS: tuple[str, ...] = tuple(_PRESETS)


def get_world_config(preset: str, **overrides: Any) -> WorldConfig:
  """The named preset, with optional field overrides."""
  if preset not in _PRESETS:
    raise ValueError(f"preset: expected one of {PRESETS}, got {preset!r}")
  cfg = _PRESETS[preset]
  return cfg.replace(**overrides) if overrides else cfg
