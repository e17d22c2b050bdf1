"""Pluggable perceptual losses for the tokenizer's image reconstruction term.

The paper's L_recon^img is MSE + LPIPS (Section 3.1, Appendix B). LPIPS (``models.lpips``, Zhang et al.
2018) needs pretrained VGG16 weights from a file, so the default perceptual term is 1 - SSIM from dm-pix
and ``"lpips"`` is selected with a weights file (``WEIGHTED`` below; the tokenizer stage binds the weights).
A new loss registers itself with ``register(name, fn)``, where ``fn(pred, target) -> [B]`` takes float
images [B, H, W, 3] in [0, 1] and returns a per-image loss (lower is better), and is picked by name
through the stage config (``loss.perceptual_kind``).

dm-pix's default SSIM filter is a depthwise convolution, which XLA:CPU runs slowly (about 0.2 s for a
forward + backward pass on 32 x 64 x 128 images here); ``gaussian_filter_matmul`` computes the same
11-tap Gaussian "valid" filter as two small banded matmuls, 10-25x faster and equal to 1e-6.
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import dm_pix

PerceptualFn = Callable[[jax.Array, jax.Array], jax.Array]

_REGISTRY: dict[str, PerceptualFn] = {}


def register(name: str, fn: PerceptualFn) -> None:
  if name in _REGISTRY:
    raise ValueError(f"perceptual loss {name!r} registered twice")
  _REGISTRY[name] = fn


def get(name: str) -> PerceptualFn:
  if name not in _REGISTRY:
    raise ValueError(f"perceptual loss: expected one of {sorted(_REGISTRY)}, got {name!r}")
  return _REGISTRY[name]


def names() -> tuple[str, ...]:
  return tuple(sorted(_REGISTRY))


@functools.lru_cache(maxsize=None)
def _band(n: int, size: int = 11, sigma: float = 1.5) -> np.ndarray:
  """[n - size + 1, n] matrix whose rows are the shifted normalised Gaussian taps ("valid" filtering)."""
  k = np.exp(-0.5 * ((np.arange(size) - size // 2) / sigma) ** 2)
  k /= k.sum()
  m = np.zeros((n - size + 1, n), np.float32)
  for i in range(n - size + 1):
    m[i, i:i + size] = k
  return m


def gaussian_filter_matmul(x: jax.Array) -> jax.Array:
  """dm-pix's SSIM filter (11 taps, sigma 1.5, valid) on [..., H, W, C] as two banded matmuls."""
  gh, gw = jnp.asarray(_band(x.shape[-3])), jnp.asarray(_band(x.shape[-2]))
  planes = jnp.moveaxis(x, -1, -3)  # [..., C, H, W]: both passes are plain (batched) matmuls
  hi = jax.lax.Precision.HIGHEST
  return jnp.moveaxis(jnp.matmul(jnp.matmul(gh, planes, precision=hi), gw.T, precision=hi), -3, -1)


def ssim(pred: jax.Array, target: jax.Array) -> jax.Array:
  """Per-image SSIM [B] of images in [0, 1] (dm-pix, fast filter). Images need H, W >= 11."""
  return dm_pix.ssim(pred, target, max_val=1.0, filter_fn=gaussian_filter_matmul)


def ssim_loss(pred: jax.Array, target: jax.Array) -> jax.Array:
  """1 - SSIM per image [B]."""
  return 1.0 - ssim(pred, target)


def no_loss(pred: jax.Array, target: jax.Array) -> jax.Array:
  return jnp.zeros(pred.shape[:1], jnp.float32)


register("ssim", ssim_loss)
register("none", no_loss)

# Perceptual terms that need a weights file: their functions take the weights as a first argument
# (``models.lpips.lpips(params, pred, target)``) and the stage binds them inside the traced loss, where
# the weights are a jit argument rather than a compile-time constant.
WEIGHTED: tuple[str, ...] = ("lpips",)
