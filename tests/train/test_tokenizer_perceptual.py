"""The tokenizer's selectable perceptual term: SSIM default, LPIPS with weights, fallback and errors."""

import os

import jax
import numpy as np
import pytest

from dynvla_jax.models import lpips
from dynvla_jax.stages import tokenizer as stage
from dynvla_jax.train import loop
from experiments import tokenizer as tokenizer_cli
from tests.models.test_lpips import BLOCKS, _params

SMALLEST = {"hidden": "32", "mlp_dim": "64", "action_hidden": "16", "data.source": "synthetic",
            "train_pool": "12", "val_size": "3", "eval.batch_size": "8", "figure_examples": "3",
            "log_every": "1", "ckpt_every": "2", "progress": "false", "decay_steps": "2", "loop.steps": "2"}


def test_default_is_ssim_and_paper_asks_for_lpips():
  assert stage.get_config("tiny").loss.perceptual_kind == "ssim"
  assert stage.get_config("paper").loss.perceptual_kind == "lpips"
  with pytest.raises(ValueError, match="perceptual_kind: expected one of"):
    stage.get_config("tiny", perceptual_kind="vgg")


def test_config_asking_for_lpips_without_weights_falls_back_with_one_warning_line():
  lines = []
  cfg = stage.resolve_perceptual(stage.get_config("paper"), warn=lines.append)
  assert cfg.loss.perceptual_kind == "ssim" and len(lines) == 1 and "\n" not in lines[0]
  assert "lpips" in lines[0] and "ssim" in lines[0] and "convert_lpips" in lines[0]
  for kept in (stage.get_config("tiny"), stage.get_config("tiny", perceptual_kind="lpips", lpips_weights="w.npz")):
    assert stage.resolve_perceptual(kept, warn=lines.append) == kept
  assert len(lines) == 1


def test_default_warning_goes_to_stderr(capsys):
  stage.resolve_perceptual(stage.get_config("tiny", perceptual_kind="lpips"))
  err = capsys.readouterr().err
  assert err.count("\n") == 1 and err.startswith("warning:")


def test_perceptual_flags():
  tiny = stage.get_config("tiny")
  with pytest.raises(ValueError, match="needs --lpips-weights.*convert_lpips"):
    stage.perceptual_from_flags(tiny, "lpips", None)
  with pytest.raises(ValueError, match="only read with --perceptual lpips"):
    stage.perceptual_from_flags(tiny, "ssim", "w.npz")
  assert stage.perceptual_from_flags(tiny, None, None) == tiny
  assert stage.perceptual_from_flags(tiny, None, "w.npz").loss.perceptual_kind == "lpips"  # weights alone
  got = stage.perceptual_from_flags(tiny, "lpips", "w.npz").loss
  assert (got.perceptual_kind, got.lpips_weights) == ("lpips", "w.npz")
  paper = stage.get_config("paper")
  assert stage.perceptual_from_flags(paper, "ssim", None).loss.perceptual_kind == "ssim"


def test_cli_lpips_without_weights_is_a_clear_error(tmp_path, capsys):
  with pytest.raises(SystemExit, match="--perceptual lpips needs --lpips-weights W.*convert_lpips"):
    tokenizer_cli.main(["--preset", "tiny", "--workdir", str(tmp_path / "run"), "--perceptual", "lpips"])
  with pytest.raises(FileNotFoundError, match="convert_lpips"):  # a missing file fails before any data
    tokenizer_cli.main(["--preset", "tiny", "--workdir", str(tmp_path / "run"), "--lpips-weights",
                        str(tmp_path / "nope.npz")])
  assert not os.path.exists(tmp_path / "run" / "data")


def test_training_with_lpips_carries_frozen_weights(tmp_path):
  # A narrow random trunk (the wiring, not the weights, is under test): the LPIPS term is logged and
  # positive, and the weights ride through the steps unchanged in the train state's extra.
  # Random codebook init and no BEV branch: less to compile, the perceptual path is unchanged.
  cfg = stage.get_config("tiny", **SMALLEST, perceptual_kind="lpips", lpips_weights="unused.npz",
                         bev_branch="false", **{"codebook.init": "random"})
  weights = _params(blocks=BLOCKS)
  train = stage.synthetic_clips(cfg.world_config(), 12, seed=0)
  res = loop.train(stage.make_task(cfg, train, weights), cfg.optim, cfg.loop, str(tmp_path))
  assert res.num_traces == 1 and all(r["loss/perceptual"] > 0 for r in res.rows)
  jax.tree.map(np.testing.assert_array_equal, jax.device_get(res.state.extra["lpips"]), weights)
  # Without init inputs the task says what it needs (at trace time: eval_shape compiles nothing).
  task = stage.make_task(cfg, train, weights)
  params, extra = jax.eval_shape(task.init, jax.random.key(0))
  with pytest.raises(ValueError, match="init_batch"):
    jax.eval_shape(task.loss, params, extra, train.train_batch(0, 2, 0), jax.random.key(0))
  assert lpips.blocks_of(task.init_batch()["lpips"]) == BLOCKS


def test_fast_ssim_filter_equals_dm_pix_default():
  """``perceptual.ssim`` (the banded-matmul Gaussian filter) is dm-pix's SSIM with its own depthwise
  filter: the same values and gradients, batched or not."""
  import dm_pix
  import jax.numpy as jnp

  from dynvla_jax.models import perceptual
  rng = np.random.default_rng(0)
  a = jnp.asarray(rng.uniform(size=(3, 24, 40, 3)), jnp.float32)
  b = jnp.clip(a + jnp.asarray(rng.normal(0, 0.1, a.shape), jnp.float32), 0, 1)
  # Jitted: op by op, dm-pix's filter compiles each of its kernels on its own (48 s against about 1 s).
  fast = jax.jit(perceptual.ssim)
  ref = jax.jit(lambda x, y: dm_pix.ssim(x, y, max_val=1.0))
  np.testing.assert_allclose(fast(a, b), ref(a, b), atol=1e-6)
  np.testing.assert_allclose(fast(a[0], b[0]), ref(a[0], b[0]), atol=1e-6)
  g_fast = jax.jit(jax.grad(lambda x: perceptual.ssim_loss(x, b).sum()))(a)
  g_ref = jax.jit(jax.grad(lambda x: (1 - dm_pix.ssim(x, b, max_val=1.0)).sum()))(a)
  np.testing.assert_allclose(g_fast, g_ref, atol=1e-6)
  assert float(fast(a, a).min()) > 0.9999  # identical images
