"""How much dynamics could the tokenizer's tokens hold, and how much could its decoders use?

    python -m benchmarks.tokenizer_bounds --preset small [--steps N] [--part encoder|oracle|both]
        [--cache-dir DIR] [--out FILE.json] [key=value overrides of the tokenizer stage config]

Two upper bounds for a trained tokenizer's numbers, each trained with the preset's batch, steps and
learning-rate schedule on the same clips (one JSON object on stdout, and in --out):

* ``encoder``: the tokenizer's encoder E_dyn and action head, trained only to regress the ego motion
  (dx, dy, dyaw) from (O_t, O_{t+1}), with no quantizer between them (the head reads the ego slots'
  continuous outputs). Val R^2 and RMSE per dimension bound what the ego tokens' action head can reach
  with this architecture and budget; the trained tokenizer's ``action`` block is the number to hold
  against it.
* ``oracle``: the tokenizer's two decoders conditioned on the *true* motion (projected into the N token
  slots in place of z_t), against the same decoders conditioned on nothing, trained on the image MSE and
  lambda_bev times the BEV cross-entropy (the perceptual term is left out). The PSNR and mIoU gain of
  ``oracle`` over ``none`` bounds what perfect ego tokens could buy the decoders at this size and
  budget; the trained tokenizer's ``token_gain_db`` / ``token_miou_gain`` are measured the same way.

A diagnostic, not a test; it reads (or generates) the tokenizer stage's clip cache.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from dynvla_jax.models import dynamics_tokenizer as dt
from dynvla_jax.stages import tokenizer as stage
from dynvla_jax.stages import tokenizer_eval
from dynvla_jax.train import config as config_lib
from dynvla_jax.train import optimizer


class MotionRegressor(nn.Module):
  """E_dyn and the action head, with no quantizer: (O_t, O_{t+1}) -> normalised (dx, dy, dyaw)."""

  config: dt.TokenizerConfig

  @nn.compact
  def __call__(self, obs_t, obs_t1):
    c = self.config
    e = dt.DynamicsTokenizer(c).encode_continuous(obs_t, obs_t1)[:, :c.n_ego]  # [B, N_ego, V]
    h = nn.gelu(nn.Dense(c.action_hidden)(e.reshape(e.shape[0], -1)), approximate=True)
    return nn.Dense(3)(h)


class MotionDecoders(nn.Module):
  """The tokenizer's decoders, with z_t replaced by a projection of the true motion (or of zeros)."""

  config: dt.TokenizerConfig
  oracle: bool

  @nn.compact
  def __call__(self, obs_t, bev_t, motion):
    c = self.config
    a = motion if self.oracle else jnp.zeros_like(motion)
    z = nn.Dense(c.num_tokens * c.d_vq)(a).reshape(a.shape[0], c.num_tokens, c.d_vq)
    tok = dt.DynamicsTokenizer(c)
    image = tok.decode_image(obs_t, z) if c.image_branch else None
    bev = tok.decode_bev(bev_t, z) if c.bev_branch else None
    return image, bev


def _normalise(cfg: dt.TokenizerConfig, action: Any) -> jax.Array:
  return (jnp.asarray(action) - jnp.asarray(cfg.action_mean)) / jnp.asarray(cfg.action_scale)


def _train(module: nn.Module, loss_fn, inputs, cfg: stage.TokenizerStageConfig, train: stage.Clips,
           steps: int, seed: int):
  """AdamW with the preset's schedule and clipping; returns the trained params."""
  batch = train.train_batch(0, cfg.loop.batch_size, seed)
  params = module.init(jax.random.key(seed), *inputs(batch))
  tx = optimizer.make(cfg.optim, steps)
  opt_state = tx.init(params)

  @jax.jit
  def step(params, opt_state, batch):
    loss, grads = jax.value_and_grad(loss_fn)(params, batch)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss

  for i in range(steps):
    params, opt_state, _ = step(params, opt_state, train.train_batch(i, cfg.loop.batch_size, seed))
  return params


def _val_batches(val: stage.Clips, max_pairs: int, bs: int = 64):
  clip, j = val.all_pairs(max_pairs)
  for s in range(0, len(clip) - bs + 1, bs):  # whole batches only: one compile
    yield val.pairs(clip[s:s + bs], j[s:s + bs])


def encoder_bound(cfg: stage.TokenizerStageConfig, train: stage.Clips, val: stage.Clips, steps: int,
                  seed: int) -> dict[str, Any]:
  m = cfg.model
  module = MotionRegressor(m)

  def loss_fn(params, b):
    return jnp.mean((module.apply(params, b.obs_t, b.obs_t1) - _normalise(m, b.action)) ** 2)

  t0 = time.perf_counter()
  params = _train(module, loss_fn, lambda b: (b.obs_t, b.obs_t1), cfg, train, steps, seed)
  apply = jax.jit(module.apply)
  pred, true = [], []
  for b in _val_batches(val, cfg.eval.max_pairs):
    pred.append(np.asarray(apply(params, b.obs_t, b.obs_t1)) * np.asarray(m.action_scale)
                + np.asarray(m.action_mean))
    true.append(b.action)
  pred, true = np.concatenate(pred), np.concatenate(true)
  rmse = np.sqrt(np.mean((pred - true) ** 2, axis=0))
  mean_rmse = true.std(axis=0).astype(np.float64)
  names = ("dx", "dy", "dyaw")
  return {"r2": dict(zip(names, (1.0 - rmse**2 / mean_rmse**2).round(4).tolist())),
          "rmse": dict(zip(names, rmse.round(4).tolist())),
          "mean_motion_rmse": dict(zip(names, mean_rmse.round(4).tolist())),
          "num_pairs": int(len(true)), "train_seconds": round(time.perf_counter() - t0, 1)}


def oracle_bound(cfg: stage.TokenizerStageConfig, train: stage.Clips, val: stage.Clips, steps: int,
                 seed: int) -> dict[str, Any]:
  m = cfg.model
  out: dict[str, Any] = {}
  for name in ("oracle", "none"):
    module = MotionDecoders(m, oracle=name == "oracle")

    def loss_fn(params, b, module=module):
      image, bev = module.apply(params, b.obs_t, b.bev_t, _normalise(m, b.action))
      loss = 0.0
      if image is not None:
        loss += jnp.mean((image - dt.image_to_float(b.obs_t1)) ** 2)
      if bev is not None:
        loss += cfg.loss.bev * jnp.mean(stage.cross_entropy(bev, b.bev_t1))
      return loss

    t0 = time.perf_counter()
    params = _train(module, loss_fn, lambda b: (b.obs_t, b.bev_t, _normalise(m, b.action)), cfg, train,
                    steps, seed)
    apply = jax.jit(module.apply)
    psnr, count, conf = 0.0, 0, 0.0
    k = m.num_bev_classes
    for b in _val_batches(val, cfg.eval.max_pairs):
      image, bev = apply(params, b.obs_t, b.bev_t, _normalise(m, b.action))
      if image is not None:
        pred = np.clip(np.asarray(image), -1, 1) * 0.5 + 0.5
        gt = np.asarray(dt.image_to_float(b.obs_t1)) * 0.5 + 0.5
        psnr += float(jnp.sum(tokenizer_eval.psnr(jnp.mean((pred - gt) ** 2, axis=(1, 2, 3)))))
      if bev is not None:
        conf = conf + np.asarray(tokenizer_eval.confusion(jnp.argmax(bev, -1), b.bev_t1, k))
      count += b.obs_t.shape[0]
    res: dict[str, Any] = {"train_seconds": round(time.perf_counter() - t0, 1)}
    if m.image_branch:
      res["psnr"] = round(psnr / count, 4)
    if m.bev_branch:
      res["miou"] = round(tokenizer_eval.miou(conf)[0], 4)
    out[name] = res
  if m.image_branch:
    out["psnr_gain_db"] = round(out["oracle"]["psnr"] - out["none"]["psnr"], 4)
  if m.bev_branch:
    out["miou_gain"] = round(out["oracle"]["miou"] - out["none"]["miou"], 4)
  return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--preset", default="small")
  ap.add_argument("--steps", type=int, default=0, help="training steps of each bound (0: the preset's)")
  ap.add_argument("--part", choices=("encoder", "oracle", "both"), default="both")
  ap.add_argument("--cache-dir", default="",
                  help="the tokenizer stage's clip cache (default: runs/PRESET/cache/tokenizer, what make run fills)")
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--out", default="")
  ap.add_argument("overrides", nargs="*", help="key=value overrides of the tokenizer stage config")
  args = ap.parse_args(argv)
  cfg = config_lib.override(stage.get_config(args.preset), config_lib.parse_overrides(args.overrides))
  steps = args.steps or cfg.loop.steps
  cache = args.cache_dir or cfg.data.cache_dir or os.path.join("runs", args.preset, "cache", "tokenizer")
  train = stage.load_clips(cfg, "train", cfg.data.train_pool or cfg.world_config().num_train, cache)
  val = stage.load_clips(cfg, "val", cfg.data.val_size or cfg.world_config().num_val, cache)
  result: dict[str, Any] = {"preset": args.preset, "steps": steps, "batch_size": cfg.loop.batch_size,
                            "seed": args.seed}
  if args.part in ("encoder", "both"):
    result["encoder"] = encoder_bound(cfg, train, val, steps, args.seed)
  if args.part in ("oracle", "both"):
    result["oracle"] = oracle_bound(cfg, train, val, steps, args.seed)
  text = json.dumps(result, indent=1)
  print(text)
  if args.out:
    with open(args.out, "w") as f:
      f.write(text + "\n")
  return result


if __name__ == "__main__":
  main(sys.argv[1:])
