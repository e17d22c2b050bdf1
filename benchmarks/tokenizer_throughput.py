"""Train-step throughput and model-FLOPs utilization (MFU) of the Dynamics Tokenizer.

    python -m benchmarks.tokenizer_throughput --preset small [--steps 30] [key=value overrides]
    python -m benchmarks.tokenizer_throughput --preset small --perceptual lpips --lpips-weights W

Prints one JSON object: steps/s and examples/s of the jitted train step (synthetic batches of the
preset's shapes, no world data needed), model FLOPs per step (counted analytically: every matmul of
the forward pass, x3 for forward + backward, the usual MFU convention; XLA's own cost analysis is
printed beside it), this machine's fp32 matmul peak (measured here with a large jnp matmul) and
MFU = model FLOPs/s / peak. With LPIPS as the perceptual term its trunk counts too: 3 VGG16 passes
per example (forward on the prediction and the target, backward to the prediction's pixels; its weights
are frozen). A benchmark, not a test.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax.models import dynamics_tokenizer as dt
from dynvla_jax.models import layers
from dynvla_jax.models import lpips as lpips_lib
from dynvla_jax.stages import tokenizer as stage
from dynvla_jax.train import config as config_lib
from dynvla_jax.train import optimizer
from dynvla_jax.train import sharding
from dynvla_jax.train import state as state_lib


def _transformer_flops(seq: int, d: int, f: int, depth: int) -> int:
  per_layer = 2 * seq * d * 3 * d + 2 * 2 * seq * seq * d + 2 * seq * d * d + 2 * 2 * seq * d * f
  return depth * per_layer


def _embed_flops(c: dt.TokenizerConfig) -> int:
  """FLOPs of the encoder's patch embedding (the stem's convolutions for frame_fusion='conv')."""
  if c.frame_fusion != "conv":
    return 2 * (2 * c.num_patches) * c.patch_size**2 * 3 * c.hidden
  h, w, cin, total = c.image_size[0], c.image_size[1], 6, 0
  for cout in layers.conv_stem_widths(c.hidden, c.patch_size):
    h, w = h // 2, w // 2
    total += 2 * h * w * 9 * cin * cout
    cin = cout
  return total + 2 * c.num_patches * c.hidden * c.hidden


def forward_flops(c: dt.TokenizerConfig) -> dict[str, int]:
  """Matmul FLOPs of one example's forward pass, by component (2 * m * n * k each)."""
  n, d, v = c.num_tokens, c.hidden, c.d_vq
  nd, nb = c.num_dec_patches, c.num_bev_patches
  dpix, bpix = c.img_dec_patch**2 * 3, c.bev_patch_size**2 * c.num_bev_classes
  out = {
      # "sequence" and "tubelet" embed 2S patches' pixels ("tubelet" runs the transformer over S of
      # them); "conv" runs its stem over both frames, then a D x D projection of S tokens.
      "encoder": _embed_flops(c) + _transformer_flops(c.num_enc_patches + n, d, c.mlp_dim, c.enc_layers)
                 + 2 * n * d * v,
      "vq": 2 * n * v * (c.m_ego if c.decouple else c.vocab_size) * (1 if not c.decouple else 1),
  }
  if c.decouple:
    out["action"] = 2 * c.n_ego * v * c.action_hidden + 2 * c.action_hidden * 3
  if c.image_branch:
    out["image_decoder"] = (2 * nd * dpix * d + 2 * n * v * d + 2 * nd * d * dpix
                            + _transformer_flops(nd + n, d, c.mlp_dim, c.dec_layers))
  if c.bev_branch:
    out["bev_decoder"] = (2 * nb * bpix * d + 2 * n * v * d + 2 * nb * d * bpix
                          + _transformer_flops(nb + n, d, c.mlp_dim, c.dec_layers))
  return out


def measure_peak(n: int = 2048, reps: int = 8) -> float:
  """Best-of-``reps`` fp32 FLOP/s of an n x n x n jnp matmul on the default device."""
  a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
  b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
  f = jax.jit(lambda a, b: a @ b)
  f(a, b).block_until_ready()
  best = float("inf")
  for _ in range(reps):
    t = time.perf_counter()
    f(a, b).block_until_ready()
    best = min(best, time.perf_counter() - t)
  return 2 * n**3 / best


def synthetic_batch(cfg: stage.TokenizerStageConfig, seed: int = 0) -> stage.TokenizerBatch:
  rs = np.random.default_rng(seed)
  b, (h, w), (hb, wb) = cfg.loop.batch_size, cfg.model.image_size, cfg.model.bev_size
  return stage.TokenizerBatch(
      obs_t=rs.integers(0, 256, (b, h, w, 3), dtype=np.uint8),
      obs_t1=rs.integers(0, 256, (b, h, w, 3), dtype=np.uint8),
      bev_t=rs.integers(0, 6, (b, hb, wb), dtype=np.uint8),
      bev_t1=rs.integers(0, 6, (b, hb, wb), dtype=np.uint8),
      action=rs.normal(size=(b, 3)).astype(np.float32))


def run(cfg: stage.TokenizerStageConfig, steps: int, peak: float | None = None) -> dict:
  mesh = sharding.make_mesh()
  batch = synthetic_batch(cfg)
  clips = stage.Clips(images=np.stack([batch.obs_t, batch.obs_t1, batch.obs_t1], axis=1),
                      bev=np.stack([batch.bev_t, batch.bev_t1], axis=1),
                      ego_motion=np.zeros((cfg.loop.batch_size, 2, 3), np.float32))
  task = stage.make_task(cfg, clips)
  tx = optimizer.make(cfg.optim, cfg.loop.steps)
  # Init inputs as the train loop passes them (codebook data init, the LPIPS weights).
  init_args = () if task.init_batch is None else (sharding.put_replicated(task.init_batch(), mesh),)
  st, shardings = state_lib.init_train_state(task.init, tx, jax.random.key(0), mesh, *init_args)
  raw = state_lib.make_train_step(task.loss, tx, optimizer.schedule(cfg.optim, steps), task.post_update)
  step = state_lib.jit_train_step(raw, shardings, mesh)
  dev_batch = sharding.shard_batch(batch, mesh)
  rng = jax.random.key(1)
  t = time.perf_counter()
  compiled = step.lower(st, dev_batch, rng).compile()
  compile_s = time.perf_counter() - t
  cost = compiled.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  for _ in range(3):  # warm-up
    st, m = step(st, dev_batch, rng)
  jax.block_until_ready(m)
  t = time.perf_counter()
  for _ in range(steps):
    st, m = step(st, dev_batch, rng)
  jax.block_until_ready((st, m))
  dt_s = (time.perf_counter() - t) / steps
  fwd = forward_flops(cfg.model)
  if cfg.loss.perceptual_kind == "lpips" and cfg.model.image_branch:
    fwd["lpips"] = lpips_lib.vgg_forward_flops(*cfg.model.image_size)  # x3 below: 2 forward + 1 backward
  model_flops = 3 * sum(fwd.values()) * cfg.loop.batch_size
  peak = peak or measure_peak()
  return {
      "device": str(jax.devices()[0].device_kind), "cpu_count": os.cpu_count(),
      "perceptual": cfg.loss.perceptual_kind,
      "platform": platform.machine(),
      # Other jobs on a shared machine lower both the peak and the step rate; MFU, their ratio, less so.
      "load_average_1min": os.getloadavg()[0],
      "batch_size": cfg.loop.batch_size, "steps_timed": steps, "compile_seconds": compile_s,
      "seconds_per_step": dt_s, "steps_per_sec": 1.0 / dt_s, "examples_per_sec": cfg.loop.batch_size / dt_s,
      "model_flops_per_step": model_flops, "forward_flops_per_example": fwd,
      "xla_flops_per_step": float(cost.get("flops", float("nan"))) if cost else None,
      "achieved_model_flops_per_sec": model_flops / dt_s, "peak_fp32_matmul_flops_per_sec": peak,
      "mfu": model_flops / dt_s / peak,
      "params": int(sum(x.size for x in jax.tree.leaves(st.params))),
  }


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__)
  p.add_argument("--preset", default="small", help=f"one of {stage.PRESETS.names}")
  p.add_argument("--steps", type=int, default=20, help="timed steps")
  p.add_argument("--perceptual", choices=("ssim", "lpips", "none"), default=None,
                 help="perceptual loss (default: the preset's)")
  p.add_argument("--lpips-weights", default=None, help="LPIPS weights .npz (experiments.convert_lpips)")
  p.add_argument("overrides", nargs="*", help="config overrides key=value")
  args = p.parse_args(argv)
  cfg = stage.get_config(args.preset, **config_lib.parse_overrides(args.overrides))
  cfg = stage.resolve_perceptual(stage.perceptual_from_flags(cfg, args.perceptual, args.lpips_weights))
  out = {"preset": args.preset, **run(cfg, args.steps)}
  print(json.dumps(out, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
