"""Reference planners for the first results table (the expert / "Human" row, constant velocity, stand
still, noisy expert) and ``evaluate``, which scores a set of plans and averages every metric overall and
per scenario family.

DynVLA (seeds/000_4e724676378177d8.txt, Table 1) lists the human expert (PDMS 94.8) among NAVSIM's
rows; constant velocity (20.6 on navtest) is NAVSIM's own baseline. NAVSIM's ``ConstantVelocityAgent`` drives straight
ahead at the current speed: poses ((i + 1) * 0.5 s * |v|, 0, 0). The noisy expert perturbs every pose of
the expert's plan with independent Gaussian noise (default 0.5 m in x and y, 0.05 rad in heading).

The planners are pure functions of ``Sample`` fields (``ego_state``, ``trajectory``); ``evaluate`` reads
``ego_state``, ``scene``, ``trajectory`` (the expert = ground truth = PDM reference) and ``family``.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax.metrics import driving, pdm, tracking
from dynvla_jax.world.config import FAMILIES, TRAJ_DT, TRAJ_LEN

METHODS: tuple[str, ...] = ("expert", "constant_velocity", "stand_still", "noisy_expert", "constant_brake")
BRAKE_DECEL = 3.0  # m/s^2, the constant-brake baseline (inside the PDM comfort bound of 4.05 m/s^2)
NOISE_STD = (0.5, 0.5, 0.05)  # m, m, rad: noisy-expert perturbation per pose
METRICS: tuple[str, ...] = ("nc", "dac", "ttc", "comfort", "ep", "pdms", "invalid", "ade", "fde",
                            "collision_3s", "light_compliance")


def constant_velocity(ego_state: jax.Array) -> jax.Array:
  """NAVSIM's constant-velocity plan [..., 8, 3] from ego states [..., 5]: straight ahead at |v|."""
  speed = jnp.hypot(ego_state[..., 0], ego_state[..., 1])
  t = TRAJ_DT * jnp.arange(1, TRAJ_LEN + 1, dtype=speed.dtype)
  x = speed[..., None] * t
  return jnp.stack([x, jnp.zeros_like(x), jnp.zeros_like(x)], -1)


def stand_still(ego_state: jax.Array) -> jax.Array:
  """Plans [..., 8, 3] that stay at the current pose."""
  return jnp.zeros(ego_state.shape[:-1] + (TRAJ_LEN, 3), ego_state.dtype)


def constant_brake(ego_state: jax.Array, decel: float = BRAKE_DECEL) -> jax.Array:
  """Plans [..., 8, 3] that brake straight ahead at ``decel`` from the current speed until standing.

  A reference for how lenient PDMS is to slow, safe plans: on the world's `small` test split it scores
  78.9 (NC 97.8, EP 57.1), above constant velocity and close to learned planners.
  """
  v = jnp.hypot(ego_state[..., 0], ego_state[..., 1])[..., None]
  t = jnp.minimum(TRAJ_DT * jnp.arange(1, TRAJ_LEN + 1, dtype=v.dtype), v / decel)
  x = v * t - 0.5 * decel * t * t
  return jnp.stack([x, jnp.zeros_like(x), jnp.zeros_like(x)], -1)


def slowed(trajectory: jax.Array, factor: float) -> jax.Array:
  """Plans [..., 8, 3] driven along their own path at ``factor`` of their speed: the pose at time t is
  the plan's pose at factor * t (linear between its poses, from the origin at t = 0).

  What a point planner (the ego-status MLP) can do for caution: slow down everywhere alike. ``factor``
  in (0, 1]; 1 returns the plans.
  """
  if not 0.0 < factor <= 1.0:
    raise ValueError(f"slowed: expected a factor in (0, 1], got {factor!r}")
  traj = jnp.asarray(trajectory)
  full = jnp.concatenate([jnp.zeros_like(traj[..., :1, :]), traj], axis=-2)  # poses at 0 .. 8 steps
  u = factor * jnp.arange(1, TRAJ_LEN + 1, dtype=traj.dtype)
  lo = jnp.minimum(jnp.floor(u).astype(jnp.int32), TRAJ_LEN - 1)
  w = (u - lo)[:, None]
  return (1.0 - w) * full[..., lo, :] + w * full[..., lo + 1, :]


def noisy_expert(trajectory: jax.Array, key: jax.Array, std: Sequence[float] = NOISE_STD) -> jax.Array:
  """The expert's plans [..., 8, 3] plus independent Gaussian noise of ``std`` per (x, y, heading)."""
  noise = jax.random.normal(key, trajectory.shape, trajectory.dtype) * jnp.asarray(std, trajectory.dtype)
  return trajectory + noise


def baseline_plans(sample: Any, key: jax.Array) -> dict[str, jax.Array]:
  """{method: plans [..., 8, 3]} for every ``METHODS`` entry, from a (batched) ``Sample``."""
  ego = jnp.asarray(sample.ego_state, jnp.float32)
  expert = jnp.asarray(sample.trajectory, jnp.float32)
  return {"expert": expert, "constant_velocity": constant_velocity(ego), "stand_still": stand_still(ego),
          "noisy_expert": noisy_expert(expert, key), "constant_brake": constant_brake(ego)}


def _take(tree, idx: np.ndarray):
  return jax.tree.map(lambda x: np.asarray(x)[idx], tree)


def evaluate(trajectories, sample: Any, *, batch_size: int = 64,
             families: Sequence[str] = FAMILIES) -> dict[str, Any]:
  """Score plans [N, 8, 3] on a batch of N samples and average every metric.

  Args:
    trajectories: [N, 8, 3] plans, one per sample.
    sample: a batched ``Sample`` (or any object with ``ego_state`` [N, 5], ``scene`` [N],
      ``trajectory`` [N, 8, 3] = expert = ground truth = PDM reference, ``family`` [N]).
    batch_size: scenes per compiled call; the last chunk is padded, so one compilation serves all.
    families: family names indexed by ``sample.family``.

  Returns:
    {"overall": {metric: mean}, "per_family": {name: {metric: mean}}, "count": N,
     "count_per_family": {name: n}} with plain floats; metrics are ``METRICS`` plus
    ``light_compliance_applicable`` (compliance over scenes with a stop line and a red light). Sub-scores
    are fractions in [0, 1] (multiply by 100 for the paper's table). ADE / FDE of invalid plans are
    measured on their replacement (standing still).
  """
  trajectories = np.asarray(trajectories, np.float32)
  n = tracking.check_shape("trajectories", trajectories, (TRAJ_LEN, 3))
  if len(n) != 1:
    raise ValueError(f"trajectories: expected shape [N, 8, 3], got {list(trajectories.shape)}")
  n = n[0]
  tracking.check_shape("sample.ego_state", sample.ego_state, (tracking.EGO_STATE_DIM,), (n,))
  tracking.check_shape("sample.trajectory", sample.trajectory, (TRAJ_LEN, 3), (n,))
  tracking.check_shape("sample.family", sample.family, (), (n,))
  per_sample: dict[str, list[np.ndarray]] = {k: [] for k in METRICS + ("light_applicable",)}
  for start in range(0, n, batch_size):
    idx = np.arange(start, start + batch_size)
    real = idx < n
    idx = np.minimum(idx, n - 1)  # pad with the last sample; padded rows are dropped below
    traj = trajectories[idx]
    scene, ego, expert = _take(sample.scene, idx), np.asarray(sample.ego_state)[idx], np.asarray(
        sample.trajectory)[idx]
    result, states = pdm.pdm_score(traj, ego, scene, expert, return_states=True)
    safe = np.where(np.asarray(result.invalid)[:, None, None], 0.0, np.nan_to_num(traj)).astype(np.float32)
    drive = driving.driving_metrics(safe, states, expert, scene)
    rows = {**result.to_dict(), **drive.to_dict()}
    for k in per_sample:
      per_sample[k].append(np.asarray(rows[k], np.float64)[real])
  values = {k: np.concatenate(v) for k, v in per_sample.items()}
  fam = np.asarray(sample.family)

  def summary(mask: np.ndarray) -> dict[str, float]:
    out = {k: float(values[k][mask].mean()) if mask.any() else float("nan") for k in METRICS}
    app = mask & (values["light_applicable"] > 0)
    light = values["light_compliance"][app]
    out["light_compliance_applicable"] = float(light.mean()) if app.any() else float("nan")
    return out

  present = [(i, name) for i, name in enumerate(families) if np.any(fam == i)]
  return {"overall": summary(np.ones(n, bool)),
          "per_family": {name: summary(fam == i) for i, name in present},
          "count": int(n), "count_per_family": {name: int(np.sum(fam == i)) for i, name in present}}
