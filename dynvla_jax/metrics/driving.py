"""Open-loop driving metrics reported beside the PDM Score: ADE, FDE, collision rate within 3 s, and
red-light compliance.

DynVLA (seeds/000_4e724676378177d8.txt, Sec. 4.2 and Appendix A) reports ADE and "the Collision Rate
within 3 seconds" (the fraction of predicted trajectories that collide within the horizon) on its
in-house data; NAVSIM v1 leaves traffic lights out of PDMS, so light compliance is reported next to it.

- ADE / FDE: mean / final Euclidean distance (m) between planned and ground-truth positions over the 8
  poses (0.5 .. 4 s).
- Collision within 3 s: 1 if the simulated ego box (the same 41 states PDMS scores) intersects any valid
  agent box at any state 0 < t <= 3 s (indices 1 .. 30), whoever is at fault. The state at t is left out
  because it is the logged present, the same for every planner.
- Red-light compliance: 0 if the ego's front-bumper centre crosses the stop line between consecutive
  simulated states i -> i + 1 while the ego's light is red at state i (the light had turned red before
  that step began); 1 otherwise, and 1 on scenes without a stop line. ``light_applicable`` marks scenes
  with a stop line and a red light at some state t .. t + 4 s, for a rate conditioned on them.
"""

from __future__ import annotations

from flax import struct
import jax
import jax.numpy as jnp

from dynvla_jax.metrics import geometry, tracking
from dynvla_jax.world import schema

COLLISION_HORIZON_S = 3.0
RED = 3  # schema.LIGHT_STATES.index("red")


@struct.dataclass
class DrivingMetrics:
  """Per-scene driving metrics (each [...], float32 unless noted)."""

  ade: jax.Array  # m
  fde: jax.Array  # m
  collision_3s: jax.Array  # {0, 1}
  light_compliance: jax.Array  # {0, 1}
  light_applicable: jax.Array  # bool

  def to_dict(self) -> dict[str, jax.Array]:
    names = ("ade", "fde", "collision_3s", "light_compliance", "light_applicable")
    return {k: getattr(self, k) for k in names}


def displacement_errors(trajectory: jax.Array, ground_truth: jax.Array) -> tuple[jax.Array, jax.Array]:
  """(ADE, FDE) [...] in m of plans [..., 8, 3] against the ground truth [..., 8, 3]."""
  d = jnp.linalg.norm(trajectory[..., :2] - ground_truth[..., :2], axis=-1)
  return jnp.mean(d, axis=-1), d[..., -1]


def collision_within(states: jax.Array, scene: schema.Scene, horizon_s: float = COLLISION_HORIZON_S
                     ) -> jax.Array:
  """1.0 if the simulated ego [41, S] overlaps any valid agent at 0 < t <= horizon (one scene)."""
  last = int(round(horizon_s / tracking.DT))
  boxes = geometry.ego_box(states[1:last + 1, :3])
  hit = geometry.boxes_intersect(boxes[:, None], scene.agent_box[1:last + 1]) & scene.agent_valid[1:last + 1]
  return jnp.any(hit).astype(jnp.float32)


def light_compliance(states: jax.Array, scene: schema.Scene) -> tuple[jax.Array, jax.Array]:
  """(compliance [] in {0, 1}, applicable [] bool) of simulated states [41, S] on one scene."""
  n = states.shape[0]
  c, s = jnp.cos(states[:, tracking.HEADING]), jnp.sin(states[:, tracking.HEADING])
  front = states[:, :2] + geometry.EGO_FRONT_LENGTH * jnp.stack([c, s], -1)  # bumper centre [41, 2]
  line = scene.road.stop_line
  crossed = geometry.segments_intersect(front[:-1], front[1:], line[0], line[1])  # [40]
  red = scene.light[:n] == RED
  violation = scene.road.has_stop_line & jnp.any(crossed & red[:-1])
  applicable = scene.road.has_stop_line & jnp.any(red)
  return 1.0 - violation.astype(jnp.float32), applicable


def driving_metrics_one(trajectory: jax.Array, states: jax.Array, ground_truth: jax.Array,
                        scene: schema.Scene) -> DrivingMetrics:
  """Driving metrics of one plan [8, 3] with its simulated states [41, S] (unbatched)."""
  ade, fde = displacement_errors(trajectory, ground_truth)
  comply, applicable = light_compliance(states, scene)
  return DrivingMetrics(ade=ade, fde=fde, collision_3s=collision_within(states, scene),
                        light_compliance=comply, light_applicable=applicable)


_driving_flat = jax.jit(jax.vmap(driving_metrics_one))


def driving_metrics(trajectory: jax.Array, states: jax.Array, ground_truth: jax.Array, scene: schema.Scene
                    ) -> DrivingMetrics:
  """Driving metrics of plans [..., 8, 3] with their simulated states [..., 41, 11] (e.g. from
  ``pdm.pdm_score(..., return_states=True)``), ground truth [..., 8, 3] and scenes [...].

  Non-finite plans should be sanitized first (``pdm.sanitize``); ADE / FDE of a non-finite plan are
  non-finite.
  """
  batch = tracking.check_shape("trajectory", trajectory, (8, 3))
  tracking.check_shape("states", states, (tracking.NUM_STATES, tracking.STATE_DIM), batch)
  tracking.check_shape("ground_truth", ground_truth, (8, 3), batch)
  tracking.check_shape("scene.agent_box", scene.agent_box, (None, None, 5), batch)
  flat = lambda x: jnp.reshape(jnp.asarray(x), (-1,) + tuple(jnp.shape(x)[len(batch):]))
  out = _driving_flat(flat(trajectory).astype(jnp.float32), flat(states).astype(jnp.float32),
                      flat(ground_truth).astype(jnp.float32), jax.tree.map(flat, scene))
  return jax.tree.map(lambda x: jnp.reshape(x, batch + x.shape[1:]), out)
