"""The shared train loop: compile once, exact resume, non-finite stop, workdir rules."""

import dataclasses
import json
import os

import chex
import jax
import numpy as np
import pytest

from dynvla_jax.train import checkpoints
from dynvla_jax.train import config as config_lib
from dynvla_jax.train import loop
from dynvla_jax.train import metrics
from dynvla_jax.train import optimizer
from dynvla_jax.train import sharding
from dynvla_jax.train import state as state_lib
from tests.train import toy

OPTIM = config_lib.OptimConfig(peak_lr=1e-2, warmup_steps=2, decay_steps=4)


def _loop(steps, **kw):
  base = dict(steps=steps, batch_size=8, log_every=1, ckpt_every=2, progress=False)
  return config_lib.LoopConfig(**{**base, **kw})


def _losses(workdir):
  return [r["loss"] for r in metrics.read(os.path.join(workdir, metrics.METRICS_FILE))]


def test_train_step_compiles_once():
  task = toy.make_task()
  tx = optimizer.make(OPTIM, 4)
  mesh = sharding.make_mesh()
  state, shardings = state_lib.init_train_state(task.init, tx, jax.random.key(0), mesh)
  raw = chex.assert_max_traces(state_lib.make_train_step(task.loss, tx), n=1)
  step = state_lib.jit_train_step(raw, shardings, mesh)
  for s in range(4):
    state, m = step(state, sharding.shard_batch(task.batch(s), mesh), jax.random.key(1))
  assert int(state.step) == 4 and int(state.extra["seen"]) == 4
  assert set(m) >= {"loss", "loss/mse", "grad_norm", "param_norm", "update_norm"}


def test_loop_counts_one_trace_and_writes_metrics(tmp_path):
  res = loop.train(toy.make_task(), OPTIM, _loop(5), str(tmp_path))
  assert res.num_traces == 1
  rows = metrics.read(os.path.join(tmp_path, metrics.METRICS_FILE))
  assert [r["step"] for r in rows] == [1, 2, 3, 4, 5]
  assert {"loss", "loss/mse", "grad_norm", "lr", "steps_per_sec"} <= set(rows[-1])
  assert checkpoints.Checkpointer(str(tmp_path)).all_steps() == [4, 5]


def test_resume_gives_identical_losses(tmp_path):
  a, b = str(tmp_path / "a"), str(tmp_path / "b")
  loop.train(toy.make_task(), OPTIM, _loop(4), a)
  first = loop.train(toy.make_task(), OPTIM, _loop(2), b)
  second = loop.train(toy.make_task(), OPTIM, _loop(4), b)
  assert first.start_step == 0 and second.start_step == 2
  assert _losses(a) == _losses(b)  # exact float equality, step by step
  pa, _, _ = checkpoints.load_params(a)
  pb, _, _ = checkpoints.load_params(b)
  chex.assert_trees_all_equal(pa, pb)


def test_non_finite_loss_names_step_and_term_and_keeps_checkpoint(tmp_path):
  wd = str(tmp_path)
  with pytest.raises(metrics.NonFiniteLossError, match=r"'loss/mse'.*at step 3") as info:
    loop.train(toy.make_task(poison_from=3), OPTIM, _loop(6), wd)
  assert info.value.step == 3 and info.value.term == "loss/mse" and info.value.last_checkpoint == 2
  ck = checkpoints.Checkpointer(wd)
  assert ck.all_steps() == [2]
  ck.close()
  params, assets, step = checkpoints.load_params(wd)
  assert step == 2 and assets == {"name": "toy"}
  assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(params))
  # The good prefix of the run is resumable.
  res = loop.train(toy.make_task(), OPTIM, _loop(4), wd)
  assert res.start_step == 2


@dataclasses.dataclass(frozen=True)
class _StageConfig:
  optim: config_lib.OptimConfig = OPTIM
  loop: config_lib.LoopConfig = config_lib.LoopConfig(steps=2, progress=False)


def test_prepare_workdir_refuses_a_different_config(tmp_path):
  wd = str(tmp_path)
  cfg = _StageConfig()
  assert loop.prepare_workdir(wd, cfg) is False
  loop.train(toy.make_task(), cfg.optim, cfg.loop, wd)
  assert loop.prepare_workdir(wd, config_lib.override(cfg, {"steps": "4"})) is True  # resumable field
  with pytest.raises(ValueError, match="loop.batch_size"):
    loop.prepare_workdir(wd, config_lib.override(cfg, {"batch_size": "4"}))
  assert loop.prepare_workdir(wd, config_lib.override(cfg, {"batch_size": "4"}), overwrite=True) is False
  assert json.load(open(os.path.join(wd, "config.json")))["loop"]["batch_size"] == 4
  assert config_lib.load(_StageConfig, wd).loop.batch_size == 4


def test_load_params_validates_the_tree(tmp_path):
  wd = str(tmp_path)
  loop.train(toy.make_task(), OPTIM, _loop(2), wd)
  expected = {"w": jax.ShapeDtypeStruct((4, 2), np.float32), "b": jax.ShapeDtypeStruct((2,), np.float32)}
  params, _, _ = checkpoints.load_params(wd, expected=expected)
  assert params["w"].shape == (4, 2)
  with pytest.raises(ValueError, match=r"w: expected \(4, 3\)"):
    checkpoints.load_params(wd, expected={**expected, "w": jax.ShapeDtypeStruct((4, 3), np.float32)})
  with pytest.raises(ValueError, match="missing extra"):
    checkpoints.load_params(wd, expected={**expected, "extra": jax.ShapeDtypeStruct((1,), np.float32)})


def test_ema_is_the_averaged_params_and_is_what_the_checkpoint_saves(tmp_path):
  decay = 0.8
  optim = dataclasses.replace(OPTIM, ema_decay=decay)
  # The same run without the average, step by step: the average is a function of its params alone.
  task = toy.make_task()
  tx = optimizer.make(OPTIM, 6)
  mesh = sharding.make_mesh()
  state, shardings = state_lib.init_train_state(task.init, tx, jax.random.fold_in(jax.random.key(0), 0), mesh)
  step = state_lib.jit_train_step(state_lib.make_train_step(task.loss, tx, optimizer.schedule(OPTIM, 6)),
                                  shardings, mesh)
  ema = jax.tree.map(np.asarray, state.params)
  for s in range(6):
    state, _ = step(state, sharding.shard_batch(task.batch(s), mesh), jax.random.fold_in(jax.random.key(0), 1))
    d = min(decay, (1 + s) / (10 + s))
    ema = jax.tree.map(lambda e, p: d * e + (1 - d) * np.asarray(p), ema, state.params)

  straight, resumed = str(tmp_path / "a"), str(tmp_path / "b")
  res = loop.train(toy.make_task(), optim, _loop(6), straight)
  loop.train(toy.make_task(), optim, _loop(4), resumed)
  loop.train(toy.make_task(), optim, _loop(6), resumed)
  chex.assert_trees_all_close(res.state.params, state.params, rtol=1e-6)  # the average does not steer training
  chex.assert_trees_all_close(res.state.ema, ema, rtol=1e-5)
  saved, _, _ = checkpoints.load_params(straight)
  chex.assert_trees_all_equal(saved, jax.device_get(res.state.ema))
  assert not np.allclose(saved["w"], np.asarray(res.state.params["w"]))
  chex.assert_trees_all_equal(checkpoints.load_params(resumed)[0], saved)  # resumes bit-exactly


def test_ema_errors_name_the_problem(tmp_path):
  with pytest.raises(ValueError, match="ema_decay.*in \\[0, 1\\)"):
    config_lib.OptimConfig(ema_decay=1.0)
  with pytest.raises(ValueError, match="init_train_state"):
    task = toy.make_task()
    tx = optimizer.make(OPTIM, 2)
    state, _ = state_lib.init_train_state(task.init, tx, jax.random.key(0), sharding.make_mesh())
    state_lib.make_train_step(task.loss, tx, ema_decay=0.9)(state, task.batch(0), jax.random.key(1))
  custom = dataclasses.replace(toy.make_task(), train_step=lambda tx, lr: state_lib.make_train_step(
      toy.make_task().loss, tx))
  with pytest.raises(ValueError, match="Task.train_step"):
    loop.train(custom, dataclasses.replace(OPTIM, ema_decay=0.9), _loop(2), str(tmp_path))
