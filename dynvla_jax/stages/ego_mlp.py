"""NAVSIM's "Ego Status MLP" baseline as a small training stage: ego status -> 8-pose trajectory.

NAVSIM (Dauner et al., 2024, the benchmark of the DynVLA paper's Table 1, seeds/000_4e724676378177d8.txt)
ships ``EgoStatusMLPAgent``, its "Ego Status MLP" baseline row: a camera-blind MLP from the ego status
(velocity, acceleration, driving command one-hot) to the 8 future poses (x, y, heading at 0.5 s steps,
ego frame at t), trained with an L1 loss. It measures how much of the PDM Score the ego state alone
explains, the floor every sensor-based planner (DynVLA included) must clear. (The DynVLA paper's own
table lists no such row; it comes from NAVSIM.)

Inputs (9): ``Sample.ego_state`` (vx, vy, ax, ay, yaw_rate), standardized, and the command one-hot
(left, straight, right, unknown). NAVSIM's status has no yaw rate; the world provides it and it is part
of the ego state here, so it is used (set ``model.use_yaw_rate=false`` for NAVSIM's 8 inputs).

Normalization (the choice of this port, NAVSIM feeds raw values): each ego-state feature is centred on
its train mean and divided by its train standard deviation; a feature whose train std is below
``MIN_STD`` (e.g. vy, exactly 0 for the world's kinematic ego) is only centred. The network's output is
de-standardized the same way with the per-(pose, coordinate) train mean and std of the trajectory, so
it predicts the trajectory directly, in metres / radians. The statistics are computed once from the
train samples and stored in the checkpoint assets, from where ``load`` reads them.

Model: ``model.depth`` hidden Dense + ReLU layers of ``model.hidden`` units (defaults 3 x 512, the
shape of NAVSIM's agent as recalled, not verified here) and a Dense(8 * 3) head initialised to zero,
so the untrained MLP plans the train-mean trajectory.

Loss (NAVSIM): the mean absolute error over the 8 x 3 trajectory values in raw units (m, m, rad),
optionally weighted per coordinate by ``loss.weights``. Logged per step: ``loss``, ``ade`` and ``fde``
(mean / final L2 error of the (x, y) positions, m).

Data: the first ``data.num_train`` train and ``data.num_test`` test samples of the world preset (only
the fields this stage reads are kept), cached as a compact .npz under ``data.cache_dir``. Each train
step's batch comes from per-epoch permutations of the train pool drawn from ``(seed, step)`` only,
so a resumed run sees the same batches.

Public API: ``load(workdir) -> EgoMLPPlanner`` whose ``plan(ego_state [B, 5], command [B])`` returns
trajectories [B, 8, 3]; ``main(config, workdir)`` trains (resuming on rerun), scores the test split with
the PDM Score next to constant velocity and writes ``WORKDIR/summary.json``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dynvla_jax import checks
from dynvla_jax.metrics import baselines
from dynvla_jax.train import checkpoints
from dynvla_jax.train import config as config_lib
from dynvla_jax.train import loop
from dynvla_jax.train import metrics as metrics_lib
from dynvla_jax.world import config as wconfig
from dynvla_jax.world import dataset as dataset_lib
from dynvla_jax.world import roads
from dynvla_jax.world import schema

STAGE = "ego_mlp"  # recorded as the checkpoint assets' "stage"; ``load`` refuses anything else
METHOD = "ego_status_mlp"  # the method name in summary.json
EGO_DIM = 5  # (vx, vy, ax, ay, yaw_rate)
NUM_COMMANDS = len(schema.COMMANDS)
MIN_STD = 1e-2  # ego-state features with a smaller train std are only centred, not scaled


_check = checks.check


# Configs --------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ModelConfig:
  """The MLP: ``depth`` hidden Dense + ReLU layers of ``hidden`` units, then Dense(8 * 3)."""

  hidden: int = 512  # hidden width (NAVSIM: 512)
  depth: int = 3  # hidden layers (NAVSIM's agent: 3)
  use_yaw_rate: bool = True  # feed the yaw rate too (NAVSIM's ego status has velocity, acceleration only)

  def __post_init__(self):
    n = "ModelConfig"
    _check(isinstance(self.hidden, int) and 1 <= self.hidden <= 65536, n, "hidden", "an int in [1, 65536]",
           self.hidden)
    _check(isinstance(self.depth, int) and 0 <= self.depth <= 16, n, "depth", "an int in [0, 16]", self.depth)


@dataclasses.dataclass(frozen=True)
class LossConfig:
  """L1 trajectory loss (NAVSIM), with optional per-coordinate weights."""

  weights: tuple[float, ...] = (1.0, 1.0, 1.0)  # (x, y, heading); NAVSIM: all 1

  def __post_init__(self):
    _check(len(self.weights) == 3 and all(w >= 0 for w in self.weights) and sum(self.weights) > 0,
           "LossConfig", "weights", "3 weights >= 0 for (x, y, heading), not all 0", self.weights)


@dataclasses.dataclass(frozen=True)
class DataConfig:
  """Which samples of the world train and test the MLP."""

  world_preset: str = "small"  # dynvla_jax.world.config preset
  num_train: int = 0  # train samples (0: the world's num_train; more reads past it, the split is endless)
  num_test: int = 0  # test samples scored (0: the world's num_test)
  cache_dir: str = ""  # where the compact train / test arrays are cached ("" = WORKDIR/data)
  world_cache_dir: str = ""  # read / fill the world's own shard cache here (shared with other stages)

  def __post_init__(self):
    n = "DataConfig"
    _check(self.world_preset in wconfig.PRESETS, n, "world_preset", f"one of {wconfig.PRESETS}",
           self.world_preset)
    _check(isinstance(self.num_train, int) and self.num_train >= 0, n, "num_train", "an int >= 0",
           self.num_train)
    _check(isinstance(self.num_test, int) and self.num_test >= 0, n, "num_test", "an int >= 0", self.num_test)
    w = wconfig.get_world_config(self.world_preset)
    _check(self.num_test <= w.num_test, n, "num_test",
           f"at most the {w.num_test} test samples of world preset {self.world_preset!r}", self.num_test)


@dataclasses.dataclass(frozen=True)
class EgoMLPConfig:
  """Everything the ego-status MLP stage reads."""

  name: str = STAGE  # run name (the checkpoint assets record the stage as ``STAGE`` regardless)
  model: ModelConfig = ModelConfig()
  loss: LossConfig = LossConfig()
  data: DataConfig = DataConfig()
  optim: config_lib.OptimConfig = config_lib.OptimConfig(peak_lr=1e-3, warmup_steps=100, weight_decay=0.0)
  loop: config_lib.LoopConfig = config_lib.LoopConfig(steps=4000, batch_size=256, log_every=100,
                                                      ckpt_every=1000)
  eval_batch: int = 64  # scenes per compiled PDM-score call
  # Also score the plans slowed to this fraction of their speed along their own path
  # (``baselines.slowed``; the summary's "slowed"): the MLP's counterpart of the policies' risk-averse
  # speed readout, since a point regressor has no distribution to read a quantile from. 0 = not scored.
  slow_factor: float = 0.0

  def __post_init__(self):
    _check(isinstance(self.eval_batch, int) and self.eval_batch >= 1, "EgoMLPConfig", "eval_batch",
           "an int >= 1", self.eval_batch)
    _check(self.slow_factor == 0.0 or 0.0 < self.slow_factor <= 1.0, "EgoMLPConfig", "slow_factor",
           "0 (off) or a factor in (0, 1]", self.slow_factor)

  def world_config(self) -> wconfig.WorldConfig:
    return wconfig.get_world_config(self.data.world_preset)


def _tiny() -> EgoMLPConfig:
  """Tests and smoke runs: seconds on CPU (plus the world generator's compilation)."""
  return EgoMLPConfig(
      model=ModelConfig(hidden=64, depth=2),
      data=DataConfig(world_preset="tiny", num_train=256, num_test=64),
      optim=config_lib.OptimConfig(peak_lr=3e-3, warmup_steps=10, weight_decay=0.0),
      loop=config_lib.LoopConfig(steps=200, batch_size=64, log_every=20, ckpt_every=100))


def _small() -> EgoMLPConfig:
  """The CPU demo: world generation, training and the PDM evaluation in under 3 minutes on 2 cores.

  The world's 4096 train samples: 2048 or 8192 score within 1 PDMS point of them on the small test split
  (the ego state carries little more), so the data budget goes no further.
  """
  return EgoMLPConfig(
      data=DataConfig(world_preset="small"),
      optim=config_lib.OptimConfig(peak_lr=1e-3, warmup_steps=100, weight_decay=0.0),
      loop=config_lib.LoopConfig(steps=2000, batch_size=256, log_every=100, ckpt_every=1000),
      # Chosen on the val split (256 scenes, the seed-0 MLP; 2026-12-24): PDMS 76.9 / 79.9 / 82.4 / 82.9
      # / 80.5 / 77.5 at factors 1 / 0.8 / 0.7 / 0.6 / 0.5 / 0.4.
      slow_factor=0.6)


def _base() -> EgoMLPConfig:
  """One GPU (or a patient CPU): the base world's 65k train samples."""
  return EgoMLPConfig(
      data=DataConfig(world_preset="base"),
      optim=config_lib.OptimConfig(peak_lr=1e-3, warmup_steps=500, weight_decay=0.0),
      loop=config_lib.LoopConfig(steps=20_000, batch_size=512, log_every=200, ckpt_every=5000))


PRESETS = config_lib.Presets(STAGE)
PRESETS.register("tiny", _tiny)
PRESETS.register("small", _small)
PRESETS.register("base", _base)
PRESETS.register("debug", _tiny)  # the house "debug" variant of every stage


def get_config(preset: str, **overrides: Any) -> EgoMLPConfig:
  return PRESETS.get(preset, **overrides)


# Data -----------------------------------------------------------------------------------------------
@struct.dataclass
class EgoData:
  """The fields of N samples this stage reads (numpy on the host). ``scene`` only for scoring."""

  ego_state: Any  # float32 [N, 5]
  command: Any  # int32 [N]
  trajectory: Any  # float32 [N, 8, 3]   the expert = ground truth = PDM reference
  family: Any  # int32 [N]
  scene: Any = None  # schema.Scene [N] (None for train data)

  def __len__(self) -> int:
    return int(np.shape(self.command)[0])

  def take(self, idx: np.ndarray) -> "EgoData":
    return jax.tree.map(lambda x: np.asarray(x)[idx], self)

  def train_batch(self, step: int, batch_size: int, seed: int) -> dict[str, np.ndarray]:
    """Batch of train step ``step``: per-epoch permutations of the pool, from ``(seed, step)`` only."""
    n = len(self)
    pos = step * batch_size + np.arange(batch_size)
    epochs = pos // n
    idx = np.empty(batch_size, np.int64)
    for e in np.unique(epochs):
      perm = np.random.default_rng((seed, 1, int(e))).permutation(n)
      idx[epochs == e] = perm[pos[epochs == e] % n]
    return {"ego_state": np.asarray(self.ego_state, np.float32)[idx],
            "command": np.asarray(self.command, np.int32)[idx],
            "trajectory": np.asarray(self.trajectory, np.float32)[idx]}


def check_data(data: EgoData) -> None:
  """ValueError(expected, got) for wrong shapes or command values."""
  n = len(data)
  want = {"ego_state": (n, EGO_DIM), "command": (n,), "trajectory": (n, wconfig.TRAJ_LEN, 3), "family": (n,)}
  for name, shape in want.items():
    got = tuple(np.shape(getattr(data, name)))
    if got != shape:
      raise ValueError(f"EgoData.{name}: expected shape {list(shape)}, got {list(got)}")
  cmd = np.asarray(data.command)
  if n and (cmd.min() < 0 or cmd.max() >= NUM_COMMANDS):
    raise ValueError(f"EgoData.command: expected ints in [0, {NUM_COMMANDS}), got range "
                     f"[{cmd.min()}, {cmd.max()}]")


def _from_sample(s: schema.Sample, with_scene: bool) -> EgoData:
  return EgoData(ego_state=np.asarray(s.ego_state, np.float32), command=np.asarray(s.command, np.int32),
                 trajectory=np.asarray(s.trajectory, np.float32), family=np.asarray(s.family, np.int32),
                 scene=jax.tree.map(np.asarray, s.scene) if with_scene else None)


def read_split(ds: dataset_lib.DrivingDataset, split: str, size: int, *, with_scene: bool,
               chunk: int = 256) -> EgoData:
  """The first ``size`` samples of ``split`` of any ``DrivingDataset``, read in chunks (images dropped)."""
  if size < 1:
    raise ValueError(f"{split} size: expected >= 1 samples, got {size}")
  if split != "train" and size > ds.size(split):
    raise ValueError(f"{split} size: expected at most the dataset's {ds.size(split)} samples, got {size}")
  parts = [_from_sample(ds.batch(split, lo, min(chunk, size - lo)), with_scene)
           for lo in range(0, size, chunk)]
  return jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *parts)


def _template(with_scene: bool) -> EgoData:
  z = np.zeros(())
  scene = None
  if with_scene:
    road = roads.RoadMap(**{f.name: z for f in dataclasses.fields(roads.RoadMap)})
    scene = schema.Scene(**{f.name: (road if f.name == "road" else z)
                            for f in dataclasses.fields(schema.Scene)})
  return EgoData(ego_state=z, command=z, trajectory=z, family=z, scene=scene)


def load_data(cfg: EgoMLPConfig, split: str, cache_dir: str,
              dataset: dataset_lib.DrivingDataset | None = None) -> EgoData:
  """The configured train or test samples: from ``dataset`` if given, else the world via the cache."""
  w = cfg.world_config()
  size = {"train": cfg.data.num_train or w.num_train, "test": cfg.data.num_test or w.num_test}[split]
  with_scene = split == "test"
  if dataset is not None:
    return read_split(dataset, split, size, with_scene=with_scene)
  path = dataset_lib.cache_file(cache_dir, "ego", split, size,
                                {"world": dataset_lib.world_identity(w), "scene": with_scene})
  treedef = jax.tree_util.tree_structure(_template(with_scene))
  if os.path.exists(path):
    with np.load(path) as z:
      return jax.tree_util.tree_unflatten(treedef, [z[f"leaf_{i}"] for i in range(treedef.num_leaves)])
  ds = dataset_lib.WorldDataset(w, cfg.data.world_cache_dir or None)
  data = read_split(ds, split, size, with_scene=with_scene, chunk=w.gen_batch * 4)
  os.makedirs(cache_dir, exist_ok=True)
  tmp = path + ".tmp.npz"
  np.savez(tmp, **{f"leaf_{i}": x for i, x in enumerate(jax.tree.leaves(data))})
  os.replace(tmp, path)
  return data


# Model ----------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Normalizer:
  """Train statistics: ego-state mean / scale [5], trajectory mean / std [8, 3] (nested tuples, JSON-able)."""

  ego_mean: tuple[float, ...]
  ego_scale: tuple[float, ...]
  traj_mean: tuple[tuple[float, ...], ...]
  traj_std: tuple[tuple[float, ...], ...]

  @classmethod
  def fit(cls, data: EgoData) -> "Normalizer":
    ego = np.asarray(data.ego_state, np.float64)
    traj = np.asarray(data.trajectory, np.float64)
    std = ego.std(axis=0)
    t_std = np.maximum(traj.std(axis=0), 1e-3)  # a constant coordinate (e.g. y = 0 everywhere) stays finite
    return cls(ego_mean=tuple(map(float, ego.mean(axis=0))),
               ego_scale=tuple(float(s) if s >= MIN_STD else 1.0 for s in std),
               traj_mean=tuple(tuple(map(float, r)) for r in traj.mean(axis=0)),
               traj_std=tuple(tuple(map(float, r)) for r in t_std))

  def to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)

  @classmethod
  def from_dict(cls, d: dict[str, Any]) -> "Normalizer":
    return cls(ego_mean=tuple(d["ego_mean"]), ego_scale=tuple(d["ego_scale"]),
               traj_mean=tuple(tuple(r) for r in d["traj_mean"]),
               traj_std=tuple(tuple(r) for r in d["traj_std"]))


class EgoMLP(nn.Module):
  """(ego_state [B, 5], command [B]) -> trajectory [B, 8, 3] in metres / radians."""

  cfg: ModelConfig
  norm: Normalizer

  @nn.compact
  def __call__(self, ego_state: jax.Array, command: jax.Array) -> jax.Array:
    ego = (ego_state.astype(jnp.float32) - jnp.asarray(self.norm.ego_mean, jnp.float32)) / jnp.asarray(
        self.norm.ego_scale, jnp.float32)
    if not self.cfg.use_yaw_rate:
      ego = ego[:, :4]
    x = jnp.concatenate([ego, jax.nn.one_hot(command, NUM_COMMANDS, dtype=jnp.float32)], axis=-1)
    for i in range(self.cfg.depth):
      x = nn.relu(nn.Dense(self.cfg.hidden, name=f"hidden_{i}")(x))
    out = nn.Dense(wconfig.TRAJ_LEN * 3, name="head", kernel_init=nn.initializers.zeros)(x)
    out = out.reshape(out.shape[0], wconfig.TRAJ_LEN, 3)
    return jnp.asarray(self.norm.traj_mean, jnp.float32) + jnp.asarray(self.norm.traj_std, jnp.float32) * out


def _dummy_inputs(batch: int = 1) -> tuple[jax.Array, jax.Array]:
  return jnp.zeros((batch, EGO_DIM), jnp.float32), jnp.zeros((batch,), jnp.int32)


def trajectory_errors(pred: jax.Array, target: jax.Array, weights: Sequence[float]) -> dict[str, jax.Array]:
  """Weighted L1 loss and ADE / FDE (m) of plans [B, 8, 3] against targets [B, 8, 3]."""
  w = jnp.asarray(weights, jnp.float32)
  l1 = jnp.mean(jnp.abs(pred - target) * w) * 3.0 / jnp.sum(w)
  dist = jnp.linalg.norm(pred[..., :2] - target[..., :2], axis=-1)  # [B, 8]
  return {"l1": l1, "ade": jnp.mean(dist), "fde": jnp.mean(dist[:, -1])}


def make_task(cfg: EgoMLPConfig, data: EgoData) -> loop.Task:
  """The ego-status MLP as a ``loop.Task``: init, L1 loss, step-indexed batches, normalization assets."""
  check_data(data)
  norm = Normalizer.fit(data)
  model = EgoMLP(cfg.model, norm)

  def init(rng):
    return model.init(rng, *_dummy_inputs())["params"], {}

  def loss_fn(params, extra, batch, rng):
    del extra, rng  # deterministic model, no extra state
    pred = model.apply({"params": params}, batch["ego_state"], batch["command"])
    err = trajectory_errors(pred, batch["trajectory"].astype(jnp.float32), cfg.loss.weights)
    return err["l1"], {"metrics": {"ade": err["ade"], "fde": err["fde"]}, "extra": {}}

  assets = {"stage": STAGE, "model_config": config_lib.to_dict(cfg.model), "normalizer": norm.to_dict(),
            "stage_config": config_lib.to_dict(cfg)}
  return loop.Task(init=init, loss=loss_fn,
                   batch=lambda step: data.train_batch(step, cfg.loop.batch_size, cfg.loop.seed),
                   progress_keys=("loss", "ade"), assets=assets)


# Loading a trained MLP ------------------------------------------------------------------------------
class EgoMLPPlanner:
  """A trained ego-status MLP: ``plan(ego_state [B, 5], command [B]) -> trajectory [B, 8, 3]`` (numpy)."""

  def __init__(self, model_cfg: ModelConfig, norm: Normalizer, params: Any):
    self.model_cfg, self.norm, self.params = model_cfg, norm, params
    model = EgoMLP(model_cfg, norm)
    self._apply = jax.jit(lambda p, e, c: model.apply({"params": p}, e, c))

  def plan(self, ego_state, command) -> np.ndarray:
    ego_state = np.asarray(ego_state, np.float32)
    command = np.asarray(command)
    if ego_state.ndim != 2 or ego_state.shape[1] != EGO_DIM:
      raise ValueError(f"ego_state: expected shape [B, {EGO_DIM}], got {list(ego_state.shape)}")
    if command.shape != ego_state.shape[:1] or not np.issubdtype(command.dtype, np.integer):
      raise ValueError(f"command: expected ints of shape [{ego_state.shape[0]}], got {command.dtype} "
                       f"{list(command.shape)}")
    if command.size and (command.min() < 0 or command.max() >= NUM_COMMANDS):
      raise ValueError(f"command: expected values in [0, {NUM_COMMANDS}), got range "
                       f"[{command.min()}, {command.max()}]")
    return np.asarray(self._apply(self.params, ego_state, command.astype(np.int32)))


def load(workdir: str, step: int | None = None) -> EgoMLPPlanner:
  """The trained planner of an ego_mlp workdir (latest checkpoint by default).

  Raises:
    ValueError: the checkpoint is not an ego_mlp run (its assets' "stage" differs or is missing), or its
      params do not match the stored model config.
    FileNotFoundError: ``workdir`` holds no checkpoint.
  """
  assets, step = checkpoints.load_assets(workdir, step)
  found = assets.get("stage") if isinstance(assets, dict) else None
  if found != STAGE:
    raise ValueError(f"{workdir}: expected an {STAGE!r} run (checkpoint assets' stage), found "
                     f"{'no stage' if found is None else repr(found)}")
  model_cfg = config_lib.from_dict(ModelConfig, assets["model_config"])
  norm = Normalizer.from_dict(assets["normalizer"])
  model = EgoMLP(model_cfg, norm)
  expected = jax.eval_shape(lambda: model.init(jax.random.key(0), *_dummy_inputs())["params"])
  params, _, _ = checkpoints.load_params(workdir, expected=expected, step=step)
  return EgoMLPPlanner(model_cfg, norm, params)


# Stage entry point ----------------------------------------------------------------------------------
OUTPUTS = ("summary.json",)


def main(config: EgoMLPConfig, workdir: str, *, overwrite: bool = False,
         dataset: dataset_lib.DrivingDataset | None = None, mesh: Any = None) -> dict[str, Any]:
  """Train (or resume) in ``workdir``, score the test split, write and return ``summary.json``.

  Args:
    config: the resolved stage config.
    workdir: the run directory; an existing run with a compatible config is resumed.
    overwrite: delete the workdir's run and summary first.
    dataset: read train / test samples from this ``DrivingDataset`` instead of the config's world
      (e.g. a ``ShardDataset`` of converted NAVSIM data, or a world of other split sizes in tests); it is
      not part of the saved config, so a resume must pass the same one.
    mesh: the training device mesh (``train.sharding.make_mesh``; default every device on data).

  Returns:
    {"method", "overall", "per_family", "count", "count_per_family", "constant_velocity" (its overall
    metrics on the same samples), "constant_velocity_per_family", "training", and "slowed" (the plans
    slowed by ``slow_factor``) when that is set}; metrics are fractions in
    [0, 1] (ADE / FDE in metres) as ``baselines.evaluate`` returns them.
  """
  t_start = time.perf_counter()
  # The evaluation settings do not change training: a finished run is re-scored with new ones.
  loop.prepare_workdir(workdir, config, overwrite=overwrite, outputs=OUTPUTS,
                       resumable=loop.RESUMABLE_KEYS + ("eval_batch", "slow_factor"))
  cache = config.data.cache_dir or os.path.join(workdir, "data")
  train = load_data(config, "train", cache, dataset)
  test = load_data(config, "test", cache, dataset)
  check_data(test)
  t_data = time.perf_counter() - t_start

  result = loop.train(make_task(config, train), config.optim, config.loop, workdir, mesh=mesh)
  t_train = time.perf_counter() - t_start - t_data

  planner = load(workdir)
  plans = np.concatenate([planner.plan(test.ego_state[i:i + 1024], test.command[i:i + 1024])
                          for i in range(0, len(test), 1024)])
  scores = baselines.evaluate(plans, test, batch_size=config.eval_batch)
  cv = baselines.evaluate(np.asarray(baselines.constant_velocity(jnp.asarray(test.ego_state))), test,
                          batch_size=config.eval_batch)
  rows = metrics_lib.read(os.path.join(workdir, metrics_lib.METRICS_FILE))  # the whole run, all reruns
  rates = [r["steps_per_sec"] for r in rows if isinstance(r.get("steps_per_sec"), (int, float))
           and np.isfinite(r["steps_per_sec"])]
  summary = {
      "method": METHOD, "overall": scores["overall"], "per_family": scores["per_family"],
      "count": scores["count"], "count_per_family": scores["count_per_family"],
      "constant_velocity": cv["overall"], "constant_velocity_per_family": cv["per_family"],
      "training": {
          "steps": config.loop.steps, "resumed_from": result.start_step, "num_traces": result.num_traces,
          "first_step_seconds": result.first_step_seconds,
          "steps_per_sec": float(np.median(rates)) if rates else None,
          "final_loss": rows[-1]["loss"] if rows else None,
          "final_ade": rows[-1].get("ade") if rows else None,
          "train_samples": len(train), "test_samples": len(test),
          "data_seconds": t_data, "train_seconds": t_train,
      },
  }
  if config.slow_factor:
    s = baselines.evaluate(np.asarray(baselines.slowed(jnp.asarray(plans), config.slow_factor)), test,
                           batch_size=config.eval_batch)
    summary["slowed"] = {"factor": config.slow_factor, "overall": s["overall"], "per_family": s["per_family"]}
  summary["training"]["total_seconds"] = time.perf_counter() - t_start
  with open(os.path.join(workdir, "summary.json"), "w") as f:
    json.dump(summary, f, indent=2)
  return summary
