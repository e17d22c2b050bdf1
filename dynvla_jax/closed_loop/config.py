"""Configuration of the closed-loop benchmark (Bench2Drive-style routes in the procedural world).

DynVLA (seeds/000_4e724676378177d8.txt, Sec. 4) evaluates closed loop on Bench2Drive (Jia et al. 2024):
fixed routes, each built around one scenario that exercises an ability, scored by route completion
and infractions. Here a route is one world scenario (``world.scenario``) driven for a time budget:
the first ``frame_dt`` seconds are a scripted prefix (the same for every planner, so that the policy
has its two camera frames), then the planner drives until it has covered ``route_length_m`` of the
route, leaves it, is blocked, or the time is up.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from dynvla_jax import checks
from dynvla_jax.world import config as wconfig


_check = checks.checker("ClosedLoopConfig")


def _multiple(x: float, step: float) -> bool:
  return math.isclose(round(x / step) * step, x, abs_tol=1e-9)


@dataclasses.dataclass(frozen=True)
class ClosedLoopConfig:
  """The held-out route set and the rules of one closed-loop evaluation (units: s, m)."""

  world_preset: str = "small"  # the world (camera resolution, agent slots) the routes are drawn from
  families: tuple[str, ...] = wconfig.FAMILIES  # route i exercises families[i % len(families)]
  routes_per_family: int = 20  # Bench2Drive-style: at least 20 per ability at `small`
  seed: int = 0  # route keys: a stream of their own, disjoint from the world's splits (``sim.route_keys``)
  duration_s: float = 30.0  # time budget after the takeover; unfinished routes get the timeout penalty
  route_length_m: float = 100.0  # route distance (rear axle, along the route) to complete
  replan_s: float = 0.5  # the planner is called every replan_s; the ego tracks its plan in between
  blocked_s: float = 15.0  # standing still this long ends the route as blocked (timeout penalty)
  deviation_m: float = 8.0  # lateral distance from the route centreline that ends the route
  # The world's clips are 5 s long, so some scripted events never end. Over a route they must: a light
  # that turns red turns green again after red_s, and a scripted hard brake is released brake_hold_s
  # after the agent would have come to rest.
  red_s: float = 8.0
  brake_hold_s: float = 2.0
  gif_routes: int = 4  # routes shown in each method's animation (0: no GIF)

  def __post_init__(self):
    _check(self.world_preset in wconfig.PRESETS, "world_preset", f"one of {wconfig.PRESETS}", self.world_preset)
    _check(isinstance(self.families, tuple) and len(self.families) > 0
           and len(set(self.families)) == len(self.families)
           and all(f in wconfig.FAMILIES for f in self.families), "families",
           f"a non-empty tuple of distinct names from {wconfig.FAMILIES}", self.families)
    _check(isinstance(self.routes_per_family, int) and 1 <= self.routes_per_family <= 10_000,
           "routes_per_family", "an int in [1, 10000]", self.routes_per_family)
    _check(isinstance(self.seed, int) and 0 <= self.seed < 2**31, "seed", "an int in [0, 2**31)", self.seed)
    _check(0.1 <= self.replan_s <= 4.0 and _multiple(self.replan_s, wconfig.SIM_DT), "replan_s",
           f"a multiple of {wconfig.SIM_DT} s in [0.1, 4.0] (the plan covers 4 s)", self.replan_s)
    _check(1.0 <= self.duration_s <= 600.0 and _multiple(self.duration_s, self.replan_s), "duration_s",
           f"a multiple of replan_s={self.replan_s} in [1, 600]", self.duration_s)
    _check(5.0 <= self.route_length_m <= 200.0, "route_length_m",
           "a float in [5, 200] (routes are 256 m polylines starting ~20-40 m behind the takeover)",
           self.route_length_m)
    _check(self.blocked_s >= 1.0, "blocked_s", "a float >= 1", self.blocked_s)
    _check(1.0 <= self.deviation_m <= 50.0, "deviation_m", "a float in [1, 50]", self.deviation_m)
    _check(self.red_s >= 1.0, "red_s", "a float >= 1", self.red_s)
    _check(self.brake_hold_s >= 0.0, "brake_hold_s", "a float >= 0", self.brake_hold_s)
    _check(isinstance(self.gif_routes, int) and 0 <= self.gif_routes <= 16, "gif_routes",
           "an int in [0, 16]", self.gif_routes)
    w = self.world_config()
    _check(_multiple(w.frame_dt, self.replan_s), "replan_s",
           f"a divisor of the world's frame_dt={w.frame_dt} s (the policy sees O_t and O_(t - frame_dt))",
           self.replan_s)

  @property
  def num_routes(self) -> int:
    return self.routes_per_family * len(self.families)

  @property
  def replan_steps(self) -> int:
    """Simulation steps (0.1 s) between two plans."""
    return int(round(self.replan_s / wconfig.SIM_DT))

  @property
  def num_replans(self) -> int:
    return int(round(self.duration_s / self.replan_s))

  @property
  def frames_back(self) -> int:
    """Replans between the policy's two camera frames O_(t - frame_dt) and O_t."""
    return int(round(self.world_config().frame_dt / self.replan_s))

  def world_config(self) -> wconfig.WorldConfig:
    return wconfig.get_world_config(self.world_preset)

  def replace(self, **overrides: Any) -> "ClosedLoopConfig":
    """A copy with some fields changed; an unknown field is a ValueError naming the valid ones."""
    valid = {f.name for f in dataclasses.fields(self)}
    unknown = sorted(set(overrides) - valid)
    if unknown:
      raise ValueError(f"unknown ClosedLoopConfig field(s) {unknown}; valid fields: {sorted(valid)}")
    return dataclasses.replace(self, **overrides)

  def to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)


_PRESETS: dict[str, ClosedLoopConfig] = {
    # Tests and smoke runs: short routes, two per family.
    "tiny": ClosedLoopConfig(world_preset="tiny", routes_per_family=2, duration_s=15.0, route_length_m=40.0,
                             blocked_s=8.0, gif_routes=2),
    # The CPU demo: 20 routes per family (160), 30 s each.
    "small": ClosedLoopConfig(world_preset="small"),
    "base": ClosedLoopConfig(world_preset="base", routes_per_family=50),
    "paper": ClosedLoopConfig(world_preset="paper", routes_per_family=50),
}
PRESETS: tuple[str, ...] = tuple(_PRESETS)


def get_config(preset: str, **overrides: Any) -> ClosedLoopConfig:
  """The named preset with optional field overrides."""
  if preset not in _PRESETS:
    raise ValueError(f"preset: expected one of {PRESETS}, got {preset!r}")
  cfg = _PRESETS[preset]
  return cfg.replace(**overrides) if overrides else cfg
