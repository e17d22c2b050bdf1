"""Stage 1 end to end on tiny synthetic data: train, resume, summary, figures, loader; exact resume.

These tests compile the tokenizer's train step several times with identical programs; the session's
persistent compilation cache (conftest.py) reads the second and later ones back instead of rebuilding them.
"""

import json
import os

import numpy as np
import pytest
from PIL import Image

from dynvla_jax.stages import tokenizer as stage
from dynvla_jax.stages import tokenizer_eval
from dynvla_jax.train import config as config_lib
from dynvla_jax.train import loop
from dynvla_jax.train import metrics

SMALLEST = {"hidden": "32", "mlp_dim": "64", "action_hidden": "16", "data.source": "synthetic",
            "train_pool": "12", "val_size": "3", "eval.batch_size": "8", "figure_examples": "3",
            "log_every": "1", "ckpt_every": "2", "progress": "false", "decay_steps": "4"}


def _config(steps, **kw):
  return stage.get_config("tiny", **{**SMALLEST, "loop.steps": str(steps), **kw})


def test_main_trains_evaluates_plots_and_resumes(tmp_path):
  wd = str(tmp_path / "run")
  s1 = stage.main(_config(2), wd)
  assert s1["training"]["resumed_from"] == 0 and s1["training"]["num_traces"] == 1
  summary = json.load(open(os.path.join(wd, "summary.json")))
  assert set(summary["codes"]) == {"ego", "env"} and 1 <= summary["codes"]["ego"]["active"] <= 64
  assert {"psnr", "ssim", "mse"} <= set(summary["image"]["model"]) and "psnr_gain_db" in summary["image"]
  assert {"miou", "pixel_accuracy"} <= set(summary["bev"]["copy"]) and "mae" in summary["action"]["model"]
  assert summary["num_pairs"] == 3 * 4  # every (clip, j) pair of the val clips, j = 1 .. F - 2
  for name in ("reconstruction", "transfer", "codes", "losses"):
    with Image.open(os.path.join(wd, "figures", f"{name}.png")) as im:
      assert im.size[0] > 100 and im.size[1] > 100
  s2 = stage.main(_config(4), wd)  # rerun with more steps: resumes from the last checkpoint
  assert s2["training"]["resumed_from"] == 2
  rows = metrics.read(os.path.join(wd, metrics.METRICS_FILE))
  assert [r["step"] for r in rows] == [1, 2, 3, 4] and "codes/ego_active" in rows[-1]
  tok, params = stage.load(wd)
  b = stage.synthetic_clips(_config(4).world_config(), 2, seed=5).pairs(np.arange(2), np.array([1, 2]))
  assert tok.encode(params, b.obs_t, b.obs_t1).shape == (2, 8)
  assert np.isfinite(summary["image"]["token_gain_db"]) and np.isfinite(summary["bev"]["token_miou_gain"])
  # Four copies of one clip, 8 pairs per eval batch: "another scene's tokens" (rolled by half a batch)
  # are then this scene's own, so the diagnostic must read exactly zero.
  one = stage.synthetic_clips(_config(4).world_config(), 1, seed=5)
  same = stage.Clips(**{f: np.repeat(getattr(one, f), 4, axis=0) for f in ("images", "bev", "ego_motion")})
  diag = tokenizer_eval.evaluate(tok, params, same, _config(4).eval)
  assert diag["image"]["token_gain_db"] == 0.0 and diag["bev"]["token_miou_gain"] == 0.0
  with pytest.raises(ValueError, match="different config"):
    stage.main(_config(4, hidden="48"), wd)


@pytest.mark.parametrize("switch", [{"decouple": "false", "restart": "true", "restart_every": "1",
                                     "restart_threshold": "1.0", "quantize_after": "1"}])
def test_resume_gives_identical_tokenizer_losses(tmp_path, switch):
  # Decoupling off, a quantizer-free first step (then the switch to the quantizer, with its data re-init
  # of the codes; the resumed run must restore the switched state) and dead-code restarts on once
  # quantizing (threshold 1.0: every code under uniform usage is re-seeded every step): the exactness
  # claim then covers the switch's and the restart path's randomness too.
  cfg4, cfg2 = _config(4, **switch), _config(2, **switch)
  train = stage.load_clips(cfg4, "train", 12, str(tmp_path / "data"))
  a, b = str(tmp_path / "a"), str(tmp_path / "b")
  ra = loop.train(stage.make_task(cfg4, train), cfg4.optim, cfg4.loop, a)
  loop.train(stage.make_task(cfg2, train), cfg2.optim, cfg2.loop, b)
  rb = loop.train(stage.make_task(cfg4, train), cfg4.optim, cfg4.loop, b)
  assert ra.num_traces == 1 and rb.num_traces == 1 and rb.start_step == 2
  la = [r["loss"] for r in metrics.read(os.path.join(a, metrics.METRICS_FILE))]
  lb = [r["loss"] for r in metrics.read(os.path.join(b, metrics.METRICS_FILE))]
  assert len(la) == 4 and la == lb  # exact equality of every step's loss
  rows = metrics.read(os.path.join(a, metrics.METRICS_FILE))
  assert [r["loss/vq"] == 0.0 for r in rows] == [True, False, False, False]  # no VQ loss before the switch
  # No restart before the switch, nor at it (the fresh codes have uniform usage), then every step.
  assert [r["vq/joint/restarted"] > 0 for r in rows] == [False, True, True, True]
  row = ra.rows[-1]
  assert "codes/joint_active" in row and "loss/act" not in row


def test_batches_depend_on_the_step_only_and_bad_batches_raise():
  cfg = _config(2)
  clips = stage.synthetic_clips(cfg.world_config(), 10, seed=0)
  b1, b2 = clips.train_batch(3, 8, seed=0), clips.train_batch(3, 8, seed=0)
  np.testing.assert_array_equal(b1.obs_t, b2.obs_t)
  assert not np.array_equal(b1.obs_t, clips.train_batch(4, 8, seed=0).obs_t)
  stage.check_batch(b1, cfg.model)
  with pytest.raises(ValueError, match="obs_t: expected dtype uint8"):
    stage.check_batch(b1.replace(obs_t=b1.obs_t.astype(np.float32) / 255.0), cfg.model)
  with pytest.raises(ValueError, match=r"action: expected float \[8, 3\]"):
    stage.check_batch(b1.replace(action=b1.action[:, :2]), cfg.model)
  with pytest.raises(ValueError, match="Clips.bev"):
    stage.Clips(images=clips.images, bev=clips.bev[:, :2], ego_motion=clips.ego_motion)


def test_unknown_override_key_names_the_valid_ones():
  with pytest.raises(ValueError, match=r"unknown config key 'modle.hidden'.*valid keys: \[.*'model.hidden'"):
    config_lib.parse_cli(["--workdir", "/tmp/x", "modle.hidden=3"], stage.PRESETS)


def test_restart_of_one_codebook_leaves_the_other(tmp_path):
  # Threshold 1.0 re-seeds every code under uniform usage at every step, but only in the env codebook.
  cfg = _config(3, restart="true", restart_every="1", restart_threshold="1.0", restart_books="env")
  assert cfg.codebook.restart_books == ("env",)
  train = stage.load_clips(cfg, "train", 12, str(tmp_path / "data"))
  result = loop.train(stage.make_task(cfg, train), cfg.optim, cfg.loop, str(tmp_path / "run"))
  rows = metrics.read(os.path.join(tmp_path / "run", metrics.METRICS_FILE))
  assert all(r["vq/ego/restarted"] == 0 for r in rows) and any(r["vq/env/restarted"] > 0 for r in rows)
  assert result.num_traces == 1
  with pytest.raises(ValueError, match=r"codebook.restart_books: expected names among .*'ego', 'env'"):
    config_lib.parse_cli(["--workdir", "/tmp/x", "codebook.restart_books=joint"], stage.PRESETS)


def test_dead_code_restart_and_fsq_are_exclusive():
  with pytest.raises(ValueError, match=r"codebook.restart: expected False with model.quantizer='fsq'"):
    config_lib.parse_cli(["--workdir", "/tmp/x", "codebook.restart=true", "model.quantizer=fsq"],
                         stage.PRESETS)


def test_dead_code_restart_and_simvq_codes_are_exclusive():
  with pytest.raises(ValueError, match=r"codebook.restart: expected False with model.vq_linear=True"):
    config_lib.parse_cli(["--workdir", "/tmp/x", "codebook.restart=true", "model.vq_linear=true"],
                         stage.PRESETS)


def test_a_warmup_longer_than_the_run_is_refused():
  # small quantizes after 800 steps: a shorter run would never train its codebooks.
  assert stage.get_config("small").codebook.quantize_after == 800
  with pytest.raises(ValueError, match=r"codebook.quantize_after: expected an int < loop.steps = 400"):
    config_lib.parse_cli(["--workdir", "/tmp/x", "--preset", "small", "--steps", "400"], stage.PRESETS)
