"""Optimizer of every stage: AdamW (b1 0.9, b2 0.95), linear warm-up + cosine decay, gradient clipping.

Appendix B trains the tokenizer, SFT and RFT alike with "AdamW ... beta1 = 0.9, beta2 = 0.95" and "a
cosine learning rate schedule with ... warm-up steps". Two parameter-path masks (big_vision
``optax.py``, openpi ``freeze_filter``): ``no_decay`` (no weight decay on 1-D params, codebooks, position
embeddings) and ``freeze`` (zero updates, e.g. the frozen tokenizer during SFT).
"""

from __future__ import annotations

import re
from typing import Any

import jax
import jax.numpy as jnp
import optax

from dynvla_jax.train import config as config_lib


def path_str(path: tuple[Any, ...]) -> str:
  """A pytree key path as "a/b/c"."""
  parts = []
  for k in path:
    for attr in ("key", "name", "idx"):
      if hasattr(k, attr):
        parts.append(str(getattr(k, attr)))
        break
    else:
      parts.append(str(k))
  return "/".join(parts)


def path_mask(params: Any, patterns: tuple[str, ...]) -> Any:
  """Bool pytree: True where the leaf's path matches any regex in ``patterns``."""
  regexes = [re.compile(p) for p in patterns]
  return jax.tree_util.tree_map_with_path(
      lambda p, _: any(r.search(path_str(p)) for r in regexes), params)


def schedule(cfg: config_lib.OptimConfig, total_steps: int) -> optax.Schedule:
  """lr(step) = peak * min(1, (step + 1) / warmup) * cosine over the remaining steps.

  Written out rather than ``optax.warmup_cosine_decay_schedule`` so that any run length works,
  including runs shorter than the warm-up (tests, smoke runs); the first step already has lr > 0.
  """
  total = cfg.decay_steps or total_steps
  warmup = cfg.warmup_steps
  peak, end = cfg.peak_lr, cfg.peak_lr * cfg.end_lr_ratio

  def lr(step):
    step = jnp.asarray(step, jnp.float32)
    warm = jnp.minimum(1.0, (step + 1.0) / max(warmup, 1))
    progress = jnp.clip((step - warmup) / max(total - warmup, 1), 0.0, 1.0)
    return warm * (end + (peak - end) * 0.5 * (1.0 + jnp.cos(jnp.pi * progress)))

  return lr


def make(cfg: config_lib.OptimConfig, total_steps: int) -> optax.GradientTransformation:
  """The optax transformation for ``total_steps`` (``cfg.decay_steps`` overrides the schedule length).

  With ``cfg.grad_accum`` = k > 1 the whole chain is wrapped in ``optax.MultiSteps``: k steps' gradients
  are averaged into one update, and the schedule runs over total_steps / k updates.
  """
  lr = schedule(cfg, max(1, total_steps // cfg.grad_accum))

  def decay_mask(params):
    no_decay = path_mask(params, cfg.no_decay)
    return jax.tree.map(lambda p, nd: jnp.ndim(p) >= 2 and not nd, params, no_decay)

  tx = optax.adamw(lr, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay, mask=decay_mask)
  if cfg.grad_clip > 0:
    tx = optax.chain(optax.clip_by_global_norm(cfg.grad_clip), tx)
  if cfg.freeze:
    def labels(params):
      frozen = path_mask(params, cfg.freeze)
      return jax.tree.map(lambda f: "frozen" if f else "trained", frozen)
    tx = optax.multi_transform({"trained": tx, "frozen": optax.set_to_zero()}, labels)
  if cfg.grad_accum > 1:
    tx = optax.MultiSteps(tx, every_k_schedule=cfg.grad_accum)
  return tx
