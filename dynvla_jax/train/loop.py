"""The train loop every stage calls: ``train(task, optim, loop, workdir, config=...)``.

A stage describes itself as a ``Task`` (init, loss, a step-indexed batch function, optional
post-update hook and metric summariser) and gets: the resolved config in ``WORKDIR/config.json``,
abstract-then-jitted init with shardings, resume from the latest Orbax checkpoint, one compiled train
step (donated state, ``fold_in(rng, step)``), metrics every ``log_every`` steps to
``WORKDIR/metrics.jsonl`` and a tqdm bar, periodic async checkpoints, and a ``NonFiniteLossError``
naming the step and loss term the moment a non-finite value is seen, before anything is saved.

Resume contract: the batch of step s is ``task.batch(s)`` (a pure function of s), the step key is
``fold_in(rng, s)`` and the state is restored bit-exactly, so a run stopped at any checkpoint and
rerun gives the same losses as an uninterrupted one (tested on CPU). Rerunning with a larger
``loop.steps`` continues training; note the cosine schedule then spans the new total unless
``optim.decay_steps`` pins it.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import time
from typing import Any, Callable, Mapping

import jax
import numpy as np
from tqdm import tqdm

from dynvla_jax.train import checkpoints
from dynvla_jax.train import config as config_lib
from dynvla_jax.train import metrics as metrics_lib
from dynvla_jax.train import optimizer
from dynvla_jax.train import sharding
from dynvla_jax.train import state as state_lib

Params = Any

# Config fields that may change between a run and its resumption (run length and bookkeeping only).
RESUMABLE_KEYS: tuple[str, ...] = (
    "loop.steps", "loop.log_every", "loop.ckpt_every", "loop.keep_checkpoints", "loop.async_checkpoints",
    "loop.progress", "loop.tensorboard")


@dataclasses.dataclass(frozen=True)
class Task:
  """What a stage plugs into ``train``."""

  init: Callable[..., tuple[Params, Any]]  # rng (, init_batch) -> (params, extra state)
  loss: state_lib.LossFn  # (params, extra, batch, rng) -> (loss, {"metrics": ..., "extra": ...})
  batch: Callable[[int], Any]  # step -> host batch (numpy pytree); must depend on the step only
  post_update: state_lib.PostUpdateFn | None = None  # (state, aux, rng) -> (state, metrics)
  summarize: Callable[[dict[str, Any]], dict[str, Any]] | None = None  # interval metrics -> logged row
  loss_terms: tuple[str, ...] = ()  # metric keys checked for NaN/inf (in this order, then "loss")
  progress_keys: tuple[str, ...] = ("loss",)  # shown in the progress bar
  # The checkpoint's "params" item: the params, or their moving average under ``optim.ema_decay``.
  inference_params: Callable[[state_lib.TrainState], Params] = state_lib.inference_params
  assets: Mapping[str, Any] = dataclasses.field(default_factory=dict)  # JSON stored with each checkpoint
  # Optional host batch handed to ``init`` as a second (jit) argument, for data-dependent inits (or
  # weights loaded from an earlier stage: passed as arguments, they never become compile-time constants).
  init_batch: Callable[[], Any] | None = None
  # Optional replacement of the standard step: (tx, lr_schedule) -> pure (state, batch, rng) -> (state,
  # metrics), e.g. RFT's rollout + inner updates. ``loss`` / ``post_update`` are then unused by the loop.
  train_step: Callable[[Any, Any], Callable] | None = None
  # Optional (step, rows) -> rows ``rows`` (a slice) of ``batch(step)``, built without the others: what
  # one process of a multi-host run loads (``sharding.process_rows``). Default: ``batch(step)[rows]``.
  local_batch: Callable[[int, slice], Any] | None = None


class _NoWriter:
  """The metrics writer of processes other than 0 (one process writes the shared workdir's files)."""

  def write(self, step: int, row: dict[str, Any]) -> None:
    del step, row

  def close(self) -> None:
    pass


@dataclasses.dataclass
class TrainResult:
  state: state_lib.TrainState
  start_step: int  # the step this invocation resumed from (0 for a fresh run)
  rows: list[dict[str, Any]]  # metrics.jsonl rows written by this invocation
  num_traces: int  # times the train step was traced (1 = compiled once)
  first_step_seconds: float | None  # wall time of this invocation's first step (compile + run)


def prepare_workdir(workdir: str, config: Any | None, *, overwrite: bool = False,
                    resumable: tuple[str, ...] = RESUMABLE_KEYS, outputs: tuple[str, ...] = ()) -> bool:
  """Create / validate ``workdir`` and write ``config.json``; returns True if a run exists to resume.

  An existing run is resumed only if its saved config differs from ``config`` in ``resumable`` fields
  at most; otherwise this raises ValueError (openpi refuses silent overwrites too). ``overwrite``
  deletes the checkpoints, metrics, config and the stage's ``outputs`` (relative paths) first.
  """
  ck_dir = os.path.join(workdir, checkpoints.CHECKPOINT_DIR)
  cfg_path = os.path.join(workdir, "config.json")
  main = sharding.is_main_process()  # with several hosts, process 0 alone changes the shared workdir
  if overwrite and main:
    for rel in (checkpoints.CHECKPOINT_DIR, metrics_lib.METRICS_FILE, "config.json") + tuple(outputs):
      path = os.path.join(workdir, rel)
      if os.path.isdir(path):
        shutil.rmtree(path)
      elif os.path.exists(path):
        os.remove(path)
  if overwrite:
    sharding.barrier("prepare_workdir/overwrite")  # nobody reads the old run while process 0 deletes it
  exists = os.path.isdir(ck_dir) and any(d.isdigit() for d in os.listdir(ck_dir))
  if exists and config is not None and os.path.exists(cfg_path):
    old = config_lib.load(type(config), workdir)
    changed = {k: v for k, v in config_lib.diff(old, config).items() if k not in resumable}
    if changed:
      raise ValueError(f"{workdir} holds a run with a different config {changed} (saved, new); pass "
                       f"--overwrite to start afresh or use another --workdir")
  if config is not None and main:
    config_lib.save(config, workdir)
  sharding.barrier("prepare_workdir")
  return exists


def train(task: Task, optim: config_lib.OptimConfig, loop: config_lib.LoopConfig, workdir: str, *,
          mesh: jax.sharding.Mesh | None = None) -> TrainResult:
  """Train ``task`` up to ``loop.steps`` in ``workdir``, resuming from its latest checkpoint.

  Call ``prepare_workdir`` first (stages do, to save their config). Raises ``NonFiniteLossError``.
  ``mesh`` (default: every device on ``data``) places the state by ``sharding.PARAM_RULES`` and splits
  each batch over its data-parallel axes; each process builds only its rows of a batch
  (``Task.local_batch``) and process 0 alone writes ``metrics.jsonl``.
  """
  mesh = mesh or sharding.make_mesh()
  own_rows = sharding.process_rows(mesh, loop.batch_size)  # ValueError if the mesh does not divide the batch
  seed_key = jax.random.key(loop.seed)
  init_key, step_key = jax.random.fold_in(seed_key, 0), jax.random.fold_in(seed_key, 1)
  tx = optimizer.make(optim, loop.steps)
  lr = optimizer.schedule(optim, loop.steps)
  ckpt = checkpoints.Checkpointer(workdir, keep=loop.keep_checkpoints, async_save=loop.async_checkpoints)
  start = ckpt.latest_step() or 0
  # Init arguments (a data batch, an earlier stage's weights) are replicated: init runs once, and a
  # replicated input needs no divisibility by the mesh.
  init_args = () if task.init_batch is None else (sharding.put_replicated(task.init_batch(), mesh),)
  if optim.ema_decay > 0 and task.train_step is not None:
    raise ValueError(f"optim.ema_decay={optim.ema_decay}: a parameter average is kept by the standard "
                     f"train step only, and this stage replaces it (Task.train_step); set it to 0")
  state, state_shardings = state_lib.init_train_state(task.init, tx, init_key, mesh, *init_args,
                                                      materialize=not start, ema=optim.ema_decay > 0)
  if start:
    state = ckpt.restore_state(start, state)
    if int(jax.device_get(state.step)) != start:
      raise ValueError(f"checkpoint {start}: expected state.step == {start}, got {int(state.step)}")

  traces = [0]
  if task.train_step is not None:
    raw_step = task.train_step(tx, lr)
  else:
    raw_step = state_lib.make_train_step(task.loss, tx, lr, task.post_update, optim.ema_decay)

  def counted_step(*args):
    traces[0] += 1  # runs at trace time only: counts compilations
    return raw_step(*args)

  step_fn = state_lib.jit_train_step(counted_step, state_shardings, mesh)
  if sharding.is_main_process():
    writer = metrics_lib.MetricsWriter(workdir, resume_step=start, tensorboard=loop.tensorboard)
  else:
    writer = _NoWriter()

  def host_batch(s: int) -> Any:
    if own_rows == slice(0, loop.batch_size):
      return task.batch(s)
    if task.local_batch is not None:
      return task.local_batch(s, own_rows)
    return jax.tree.map(lambda x: x[own_rows] if np.ndim(x) else x, task.batch(s))

  rows: list[dict[str, Any]] = []
  pending: list[tuple[int, dict[str, Any]]] = []
  bar = tqdm(total=loop.steps, initial=start, disable=not loop.progress, dynamic_ncols=True,
             desc=os.path.basename(os.path.normpath(workdir)), mininterval=1.0)
  first_step_seconds = None
  t_interval, n_interval = time.perf_counter(), 0

  def flush(step: int) -> None:
    """Fetch pending metrics, fail on non-finite values, write one row."""
    nonlocal t_interval, n_interval
    host = jax.device_get([m for _, m in pending])
    steps = [s for s, _ in pending]
    bad = metrics_lib.find_non_finite(list(zip(steps, host)), task.loss_terms)
    if bad is not None:
      ckpt.wait()  # let earlier (good) async saves finish; the bad state is never saved
      bar.close()
      writer.close()
      raise metrics_lib.NonFiniteLossError(bad[0], bad[1], bad[2], ckpt.latest_step(), ckpt.directory)
    row = metrics_lib.reduce(host)
    if task.summarize is not None:
      row = task.summarize(row)
    row = {k: v for k, v in row.items() if np.ndim(v) == 0}
    elapsed = time.perf_counter() - t_interval
    row["steps_per_sec"] = n_interval / elapsed if n_interval and elapsed > 0 else float("nan")
    writer.write(step, row)
    rows.append({"step": step, **row})
    bar.set_postfix(metrics_lib.format_postfix(row, tuple(task.progress_keys) + ("steps_per_sec",)))
    pending.clear()
    t_interval, n_interval = time.perf_counter(), 0

  try:
    for s in range(start, loop.steps):
      batch = sharding.shard_batch(host_batch(s), mesh)
      t0 = time.perf_counter()
      state, m = step_fn(state, batch, step_key)
      if first_step_seconds is None:
        jax.block_until_ready(m)  # once: separates compile time from the steps/s measurement
        first_step_seconds = time.perf_counter() - t0
        t_interval = time.perf_counter()
      else:
        n_interval += 1
      done = s + 1
      pending.append((done, m))
      bar.update(1)
      is_ckpt = done % loop.ckpt_every == 0 or done == loop.steps
      if done % loop.log_every == 0 or is_ckpt:
        flush(done)
      if is_ckpt:
        ckpt.save(done, state, task.inference_params(state), dict(task.assets))
    ckpt.wait()
  finally:
    bar.close()
    writer.close()
    ckpt.close()
  return TrainResult(state=state, start_step=start, rows=rows, num_traces=traces[0],
                     first_step_seconds=first_step_seconds)
