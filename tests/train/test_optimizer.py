"""Optimizer: warm-up + cosine schedule, weight-decay and freeze masks by parameter path."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynvla_jax.train import config as config_lib
from dynvla_jax.train import optimizer


def test_schedule_warmup_then_cosine():
  cfg = config_lib.OptimConfig(peak_lr=1e-3, warmup_steps=4, end_lr_ratio=0.1)
  lr = optimizer.schedule(cfg, total_steps=14)
  np.testing.assert_allclose([lr(s) for s in range(4)], [2.5e-4, 5e-4, 7.5e-4, 1e-3], rtol=1e-6)
  np.testing.assert_allclose(lr(9), 1e-4 + 0.9e-3 * 0.5, rtol=1e-5)  # half-way through the cosine
  np.testing.assert_allclose(lr(14), 1e-4, rtol=1e-5)
  short = optimizer.schedule(cfg, total_steps=2)  # a run shorter than the warm-up still works
  assert np.isfinite(float(short(1))) and float(short(1)) > 0
  pinned = optimizer.schedule(config_lib.OptimConfig(peak_lr=1e-3, warmup_steps=4, decay_steps=14,
                                                     end_lr_ratio=0.1), 100)
  np.testing.assert_allclose(pinned(9), lr(9), rtol=1e-6)


def test_freeze_and_no_decay_masks():
  params = {"enc": {"kernel": jnp.ones((2, 2)), "bias": jnp.ones(2)}, "vq": {"codebook": jnp.ones((3, 2))},
            "dec": {"kernel": jnp.ones((2, 2))}}
  cfg = config_lib.OptimConfig(peak_lr=0.1, warmup_steps=0, weight_decay=0.5, freeze=(r"^dec/",), grad_clip=0)
  tx = optimizer.make(cfg, 10)
  zero = jax.tree.map(jnp.zeros_like, params)
  updates, _ = tx.update(zero, tx.init(params), params)
  # With zero gradients only weight decay moves params: kernels decay, biases and codebooks do not,
  # and the frozen decoder gets no update at all.
  assert float(jnp.abs(updates["enc"]["kernel"]).sum()) > 0
  assert float(jnp.abs(updates["enc"]["bias"]).sum()) == 0
  assert float(jnp.abs(updates["vq"]["codebook"]).sum()) == 0
  assert float(jnp.abs(updates["dec"]["kernel"]).sum()) == 0
  assert optimizer.path_str(jax.tree_util.tree_leaves_with_path(params)[0][0]) == "dec/kernel"


def test_gradient_clipping():
  params = {"w": jnp.zeros(4)}
  cfg = config_lib.OptimConfig(peak_lr=0.1, warmup_steps=0, grad_clip=1.0, weight_decay=0.0)
  tx = optimizer.make(cfg, 10)

  def second_update(first_grad):
    state = tx.init(params)
    _, state = tx.update({"w": jnp.full(4, first_grad)}, state, params)
    upd, _ = tx.update({"w": jnp.full(4, 0.5)}, state, params)
    return upd["w"]

  # [0.5] * 4 has global norm 1.0; a gradient of 100s is clipped to exactly that, so Adam's moments
  # (and the second update) are the same as after a first gradient of 0.5s.
  np.testing.assert_allclose(second_update(100.0), second_update(0.5), rtol=1e-5)
  with pytest.raises(ValueError, match="grad_clip"):
    config_lib.OptimConfig(grad_clip=-1.0)
