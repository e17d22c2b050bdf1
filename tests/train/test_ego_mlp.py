"""The ego-status MLP stage (NAVSIM's Ego Status MLP baseline) end to end on the tiny world, on CPU.

Every test reads the session world ``tiny_world_cfg`` (through ``main``'s ``dataset`` argument), so the
world generator compiles once per session; the first 64 train and 16 test samples are used.
"""

import dataclasses
import json
import os

import numpy as np
import pytest

from dynvla_jax.stages import ego_mlp as stage
from dynvla_jax.train import config as config_lib
from dynvla_jax.train import loop
from dynvla_jax.train import metrics
from tests.train import toy

SMALLEST = {"hidden": "32", "num_train": "64", "num_test": "16", "eval_batch": "16", "batch_size": "16",
            "log_every": "2", "ckpt_every": "2", "progress": "false", "decay_steps": "6"}


@pytest.fixture(scope="module")
def world(tiny_world):
  return tiny_world


def _config(steps, **kw):
  return stage.get_config("tiny", **{**SMALLEST, "loop.steps": str(steps), **kw})


def _check_scores(scores):
  for k in ("pdms", "nc", "dac", "ttc", "comfort", "ep"):
    assert 0.0 <= scores[k] <= 1.0, (k, scores[k])
  assert np.isfinite(scores["ade"]) and scores["ade"] >= 0


def test_main_trains_scores_and_resumes(tmp_path, world):
  wd = str(tmp_path / "run")
  s1 = stage.main(_config(4), wd, dataset=world)
  summary = json.load(open(os.path.join(wd, "summary.json")))
  assert summary["method"] == "ego_status_mlp" and summary["count"] == 16
  _check_scores(summary["overall"])
  _check_scores(summary["constant_velocity"])
  assert summary["per_family"] and all(0.0 <= f["pdms"] <= 1.0 for f in summary["per_family"].values())
  assert sum(summary["count_per_family"].values()) == 16
  assert s1["training"]["resumed_from"] == 0 and s1["training"]["num_traces"] == 1
  assert s1["training"]["train_samples"] == 64

  s2 = stage.main(_config(6), wd, dataset=world)  # more steps: resumes from the last checkpoint
  assert s2["training"]["resumed_from"] == 4 and s2["training"]["steps"] == 6
  rows = metrics.read(os.path.join(wd, metrics.METRICS_FILE))
  assert [r["step"] for r in rows] == [2, 4, 6] and {"loss", "ade", "fde"} <= set(rows[-1])
  with pytest.raises(ValueError, match="different config"):
    stage.main(_config(6, hidden="48"), wd, dataset=world)
  # The slowed plans are scored beside the plans; an evaluation setting, so the finished run is reused.
  s3 = stage.main(_config(6, slow_factor="0.5"), wd, dataset=world)
  assert s3["training"]["resumed_from"] == 6 and s3["overall"] == s2["overall"]
  assert s3["slowed"]["factor"] == 0.5 and "slowed" not in s2
  _check_scores(s3["slowed"]["overall"])
  with pytest.raises(ValueError, match="slow_factor"):
    _config(6, slow_factor="1.5")

  planner = stage.load(wd)
  test = stage.read_split(world, "test", 4, with_scene=False)
  plans = planner.plan(test.ego_state, test.command)
  assert plans.shape == (4, 8, 3) and plans.dtype == np.float32 and np.all(np.isfinite(plans))
  with pytest.raises(ValueError, match=r"command: expected values in \[0, 4\)"):
    planner.plan(test.ego_state, np.full(4, 7))
  with pytest.raises(ValueError, match=r"ego_state: expected shape \[B, 5\]"):
    planner.plan(test.ego_state[:, :4], test.command)


def test_loss_decreases_on_a_fixed_dataset(tmp_path, world):
  cfg = stage.get_config("tiny", steps="50", batch_size="32", log_every="10", ckpt_every="50",
                         progress="false")
  train = stage.read_split(world, "train", 64, with_scene=False)
  b1, b2 = train.train_batch(3, 32, seed=0), train.train_batch(3, 32, seed=0)
  np.testing.assert_array_equal(b1["trajectory"], b2["trajectory"])  # batches depend on (seed, step) only
  assert not np.array_equal(b1["trajectory"], train.train_batch(4, 32, seed=0)["trajectory"])
  res = loop.train(stage.make_task(cfg, train), cfg.optim, cfg.loop, str(tmp_path))
  losses = [r["loss"] for r in res.rows]
  # The zero-initialised head starts at the train-mean trajectory; the MLP must learn well past it.
  assert len(losses) == 5 and losses[-1] < 0.6 * losses[0], losses
  assert res.rows[-1]["ade"] < res.rows[0]["ade"]


def test_load_refuses_a_workdir_of_another_stage(tmp_path):
  cfg = config_lib.LoopConfig(steps=1, log_every=1, ckpt_every=1, progress=False, async_checkpoints=False)
  optim = stage.EgoMLPConfig().optim
  no_stage, other = str(tmp_path / "toy"), str(tmp_path / "tokenizer")
  loop.train(toy.make_task(), optim, cfg, no_stage)  # assets {"name": "toy"}: no stage at all
  loop.train(dataclasses.replace(toy.make_task(), assets={"stage": "tokenizer"}), optim, cfg, other)
  with pytest.raises(ValueError, match="expected an 'ego_mlp' run .*found no stage"):
    stage.load(no_stage)
  with pytest.raises(ValueError, match="expected an 'ego_mlp' run .*found 'tokenizer'"):
    stage.load(other)


@pytest.mark.parametrize("key,value,match", [
    ("hidden", "0", r"ModelConfig\.hidden: expected an int in \[1, 65536\]"),
    ("depth", "-1", r"ModelConfig\.depth"),
    ("num_test", "100000", r"DataConfig\.num_test: expected at most the 64 test samples"),
    ("world_preset", "huge", r"DataConfig\.world_preset: expected one of"),
    ("weights", "(1.0, 2.0)", r"LossConfig\.weights"),
    ("eval_batch", "0", r"EgoMLPConfig\.eval_batch"),
    ("peak_lr", "2.0", r"OptimConfig\.peak_lr"),
])
def test_bad_config_values_name_the_field(key, value, match):
  with pytest.raises(ValueError, match=match):
    stage.get_config("tiny", **{key: value})
