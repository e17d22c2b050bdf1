"""Accelerator check: each stage's train step at ``base`` in bf16 -> step time, throughput, MFU, memory.

    python -m experiments.gpu_check --out runs/gpu_check.json [--steps 10] [--stages tokenizer,sft,rft] \
        [--mesh data=1,fsdp=1]
    python -m experiments.gpu_check --out /tmp/gpu_check.json --force-cpu    # tiny presets, tests the code

On a machine without an accelerator it prints one line and exits 0 (``--force-cpu`` runs the tiny presets
on the CPU instead, to check the code path). For each stage it builds the stage's real train step (the
same ``make_task`` / ``make_train_step`` as training, bf16 compute, on the ``--mesh`` mesh, default every
device on data) over synthetic inputs of the preset's shapes (random images and token ids; RFT scores
rollouts against all-zero scenes, which costs what a real scene costs), compiles it, runs ``--warmup``
steps, then times ``--steps`` steps and writes per stage:

* ``step_seconds``, ``samples_per_sec`` and ``tokens_per_sec`` (tokens through the network per step:
  tokenizer patches + queries, SFT prefix + targets, RFT generated + re-scored tokens);
* ``flops_per_step_xla`` (XLA's cost analysis of the compiled step; it counts a while loop's body once,
  so it misses most of the RFT decode loop) and ``flops_per_step_analytic`` (6 N per trained token and
  2 N per forward-only token, N = the non-embedding parameters), ``mfu`` against the device's peak
  dense bf16 FLOP/s (``PEAK_BF16_FLOPS``; ``mfu_source`` says which count it used);
* ``memory``: the compiled step's argument / output / temporary bytes and the device's peak bytes in
  use so far (``memory_stats``; the peak is process-wide, so run one stage per process with
  ``--stages`` for per-stage peaks).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from typing import Any, Callable

import jax
import numpy as np

# Peak dense bf16 tensor FLOP/s per device, by a substring of ``device.device_kind`` (first match wins).
PEAK_BF16_FLOPS: tuple[tuple[str, float], ...] = (
    ("H100 PCIe", 756e12), ("H200", 989e12), ("H100", 989e12), ("GH200", 989e12), ("A100", 312e12),
    ("L40S", 362e12), ("L4", 121e12), ("A10G", 70e12), ("V100", 125e12),
    ("TPU v5p", 459e12), ("TPU v5 lite", 197e12), ("TPU v5e", 197e12), ("TPU v4", 275e12),
)
STAGES = ("tokenizer", "sft", "rft")


def peak_flops(device_kind: str) -> float | None:
  """The peak dense bf16 FLOP/s of one device of this kind, or None if unknown."""
  return next((v for k, v in PEAK_BF16_FLOPS if k.lower() in device_kind.lower()), None)


@dataclasses.dataclass(frozen=True)
class StageBench:
  """One stage's step, ready to compile: init, step, batches and the per-step work it does."""

  name: str
  preset: str
  init: Callable[[], tuple[Any, Any]]  # () -> (state, state shardings)
  step: Callable  # pure (state, batch, rng) -> (state, metrics)
  batch: Callable[[int], Any]  # step -> host batch
  batch_size: int  # contexts / examples per batch (split over the data-parallel axes)
  samples: int  # examples per step (RFT: generated sequences)
  tokens: int  # tokens through the network per step
  flops_analytic: float | None  # per step


def _nonembedding_params(params: Any) -> int:
  from dynvla_jax.train import optimizer

  return int(sum(np.prod(x.shape) for p, x in jax.tree_util.tree_leaves_with_path(params)
                 if x.ndim >= 2 and "embed" not in optimizer.path_str(p)))


def _tokenizer_bench(preset: str, mesh: Any, force_cpu: bool) -> StageBench:
  from dynvla_jax.stages import tokenizer as stage
  from dynvla_jax.train import optimizer, sharding, state as state_lib

  cfg = stage.get_config(preset, **({"model.dtype": "bfloat16"} if force_cpu else {}))
  b = cfg.loop.batch_size
  clips = stage.synthetic_clips(cfg.world_config(), max(b, cfg.codebook.init_pairs), seed=0)
  task = stage.make_task(cfg, clips)
  tx = optimizer.make(cfg.optim, cfg.loop.steps)
  init_batch = sharding.put_replicated(task.init_batch(), mesh) if task.init_batch is not None else None

  def init():
    args = () if init_batch is None else (init_batch,)
    return state_lib.init_train_state(task.init, tx, jax.random.key(0), mesh, *args)

  m = cfg.model
  h, w = m.image_size
  patches = (h // m.patch_size) * (w // m.patch_size)
  dec = m.dec_patch_size or m.patch_size
  tokens = b * (2 * patches + m.n_ego + m.n_env + (h // dec) * (w // dec)
                + (m.bev_size[0] // m.bev_patch_size) * (m.bev_size[1] // m.bev_patch_size))
  return StageBench("tokenizer", preset, init, state_lib.make_train_step(task.loss, tx, None, task.post_update),
                    lambda s: task.batch(s), b, b, tokens, None)


def _sft_bench(preset: str, mesh: Any, force_cpu: bool) -> StageBench:
  from dynvla_jax.models import policy as policy_lib
  from dynvla_jax.stages import synthetic
  from dynvla_jax.train import optimizer, state as state_lib

  cfg, model_cfg, task = synthetic.sft_task(preset, bf16=force_cpu)
  b = cfg.loop.batch_size
  tx = optimizer.make(cfg.optim, cfg.loop.steps)
  n = _nonembedding_params(policy_lib.abstract_params(model_cfg))
  tokens = b * model_cfg.cache_len  # prefix + targets
  return StageBench("sft", preset, lambda: state_lib.init_train_state(task.init, tx, jax.random.key(0), mesh),
                    state_lib.make_train_step(task.loss, tx), task.batch, b, b, tokens, 6.0 * n * tokens)


def _zero_scenes(w: Any, size: int) -> Any:
  """World samples of the right shapes without generating them (all-zero scenes, random images)."""
  from dynvla_jax.world import dataset
  from dynvla_jax.world import generate as gen

  keys, fams = dataset.scene_keys(w, "train", 0, w.gen_batch)
  shapes = jax.eval_shape(gen.batch_generator(w), keys, jax.numpy.asarray(fams))
  rng = np.random.default_rng(0)

  def fill(x):
    shape = (size,) + tuple(x.shape[1:])
    if x.dtype == np.uint8:
      return rng.integers(0, 256, shape, dtype=np.uint8)
    return np.zeros(shape, x.dtype)

  return jax.tree.map(fill, shapes)


def _rft_bench(preset: str, mesh: Any, force_cpu: bool) -> StageBench:
  from dynvla_jax.actions import fast_jax
  from dynvla_jax.models import policy as policy_lib
  from dynvla_jax.stages import rft, sft, synthetic
  from dynvla_jax.train import optimizer, sharding, state as state_lib

  cfg, fast_tok, vocab, model_cfg = synthetic.policy_setup(preset, force_cpu)
  rcfg = rft.get_config(preset)
  b, g = rcfg.loop.batch_size, rcfg.grpo.group
  contexts = rft.Contexts.from_samples(_zero_scenes(cfg.world_config(), 2 * b))
  model = policy_lib.Policy(model_cfg)
  tx = optimizer.make(rcfg.optim, rcfg.loop.steps)
  params = jax.device_get(policy_lib.init_jit(model_cfg, jax.random.key(0)))

  def init():
    return state_lib.init_train_state(lambda rng, p: (p, {"ref": p}), tx, jax.random.key(0), mesh,
                                      sharding.put_replicated(params, mesh))

  step = rft.make_train_step(model, vocab, fast_jax.tables(fast_tok), rcfg.grpo, mesh)(tx, None)
  n = _nonembedding_params(params)
  seq = b * g * model_cfg.cache_len  # re-scored sequences (reference log-probs + each update)
  decoded = b * (model_cfg.prefix_len + g * model_cfg.max_len)  # prefill once per context, then G samples
  flops = 2.0 * n * decoded + 2.0 * n * seq + 6.0 * n * seq * rcfg.grpo.inner_updates
  return StageBench("rft", preset, init, step,
                    lambda s: contexts.batch(sft.train_indices(len(contexts), s, b, 0), vocab), b, b * g,
                    decoded + seq * (1 + rcfg.grpo.inner_updates), flops)


BUILDERS = {"tokenizer": _tokenizer_bench, "sft": _sft_bench, "rft": _rft_bench}


def _flops_xla(compiled: Any) -> float | None:
  try:
    ca = compiled.cost_analysis()
  except Exception:  # not every backend / release implements it
    return None
  if isinstance(ca, (list, tuple)):  # older releases: one dict per program
    ca = ca[0] if ca else {}
  flops = (ca or {}).get("flops")
  return float(flops) if flops is not None and flops > 0 else None


def _memory(compiled: Any) -> dict[str, Any]:
  out: dict[str, Any] = {}
  try:
    m = compiled.memory_analysis()
    for k in ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes", "alias_size_in_bytes"):
      if hasattr(m, k):
        out[k] = int(getattr(m, k))
  except Exception:
    pass
  stats = jax.local_devices()[0].memory_stats() or {}
  for k in ("peak_bytes_in_use", "bytes_in_use", "bytes_limit"):
    if k in stats:
      out[k] = int(stats[k])
  return out


def run_stage(bench: StageBench, mesh: Any, steps: int, warmup: int, peak: float | None) -> dict[str, Any]:
  """Compile, warm up and time one stage's step; the measurements as a JSON-able dict."""
  from dynvla_jax.train import sharding, state as state_lib

  sharding.check_batch_size(bench.batch_size, mesh, what=f"{bench.name} batch size")
  t0 = time.perf_counter()
  state, shardings = bench.init()
  jax.block_until_ready(state)
  t_init = time.perf_counter() - t0
  step = state_lib.jit_train_step(bench.step, shardings, mesh)
  key = jax.random.key(1)
  t0 = time.perf_counter()
  compiled = step.lower(state, sharding.shard_batch(bench.batch(0), mesh), key).compile()
  t_compile = time.perf_counter() - t0
  for s in range(warmup):
    state, m = compiled(state, sharding.shard_batch(bench.batch(s), mesh), key)
  jax.block_until_ready(state)
  batches = [sharding.shard_batch(bench.batch(warmup + s), mesh) for s in range(steps)]
  t0 = time.perf_counter()
  for b in batches:
    state, m = compiled(state, b, key)
  jax.block_until_ready((state, m))
  dt = (time.perf_counter() - t0) / steps
  loss = float(jax.device_get(m["loss"]))
  flops_xla = _flops_xla(compiled)
  total_peak = peak * mesh.size if peak else None
  out = {"preset": bench.preset, "step_seconds": dt, "samples_per_step": bench.samples,
         "samples_per_sec": bench.samples / dt, "tokens_per_step": bench.tokens,
         "tokens_per_sec": bench.tokens / dt, "flops_per_step_xla": flops_xla,
         "flops_per_step_analytic": bench.flops_analytic, "init_seconds": t_init,
         "compile_seconds": t_compile, "timed_steps": steps, "last_loss": loss,
         "memory": _memory(compiled)}
  source = "analytic" if bench.name == "rft" or flops_xla is None else "xla"
  flops = bench.flops_analytic if source == "analytic" else flops_xla
  out["mfu_source"] = source if flops else None
  out["mfu"] = flops / dt / total_peak if flops and total_peak else None
  return out


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--out", required=True, help="JSON file to write")
  parser.add_argument("--steps", type=int, default=10, help="timed steps per stage")
  parser.add_argument("--warmup", type=int, default=2, help="untimed steps after compilation")
  parser.add_argument("--stages", default=",".join(STAGES), help=f"comma-separated subset of {STAGES}")
  parser.add_argument("--mesh", default=None, help="device mesh, e.g. data=8 (default: every device on data)")
  parser.add_argument("--force-cpu", action="store_true", help="run the tiny presets on CPU (tests the code)")
  args = parser.parse_args(argv)
  stages = tuple(s.strip() for s in args.stages.split(",") if s.strip())
  bad = [s for s in stages if s not in STAGES]
  if bad or not stages:
    raise ValueError(f"--stages: expected a comma-separated subset of {STAGES}, got {args.stages!r}")
  if args.steps < 1 or args.warmup < 0:
    raise ValueError(f"--steps / --warmup: expected >= 1 / >= 0, got {args.steps} / {args.warmup}")

  from dynvla_jax.train import sharding

  sharding.initialize_distributed()
  backend = jax.default_backend()
  if backend == "cpu" and not args.force_cpu:
    print(f"gpu_check: no accelerator (JAX backend {backend!r}); nothing measured "
          f"(--force-cpu runs the tiny presets on CPU)")
    return 0
  preset = "tiny" if backend == "cpu" else "base"
  mesh = sharding.make_mesh(args.mesh)
  device = jax.devices()[0]
  peak = peak_flops(device.device_kind)
  report: dict[str, Any] = {
      "backend": backend, "device_kind": device.device_kind, "num_devices": jax.device_count(),
      "mesh": sharding.describe(mesh), "jax_version": jax.__version__, "dtype": "bfloat16",
      "peak_bf16_flops_per_device": peak, "stages": {}}
  for name in stages:
    bench = BUILDERS[name](preset, mesh, backend == "cpu")
    report["stages"][name] = run_stage(bench, mesh, args.steps, args.warmup, peak)
    r = report["stages"][name]
    mfu = f"{100 * r['mfu']:.1f}%" if r["mfu"] is not None else "n/a"
    print(f"{name:9s} {preset}: {1e3 * r['step_seconds']:.1f} ms/step, {r['samples_per_sec']:.1f} samples/s, "
          f"{r['tokens_per_sec']:.0f} tokens/s, MFU {mfu}, peak memory "
          f"{r['memory'].get('peak_bytes_in_use', 0) / 2**30:.2f} GiB", flush=True)
  os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
  if sharding.is_main_process():
    with open(args.out, "w") as f:
      json.dump(report, f, indent=2)
  return 0


if __name__ == "__main__":
  sys.exit(main())
