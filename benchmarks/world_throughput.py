"""Benchmark: world generation throughput (samples/s) on this machine.

  python -m benchmarks.world_throughput --preset small [--batches 8] [--gen-batch 64]

Each sample carries all its frames (k_max + 2 camera images, k_max + 1 BEV maps), the expert
trajectory and the scene data. Prints one JSON object. Compilation is excluded and reported apart.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import time

PRESETS = ("tiny", "small", "base", "paper")


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__)
  ap.add_argument("--preset", default="small", choices=PRESETS)
  ap.add_argument("--batches", type=int, default=8)
  ap.add_argument("--gen-batch", type=int, default=None)
  ap.add_argument("--host-devices", type=int, default=1,
                  help="split the CPU into N XLA devices and shard the scenes across them")
  args = ap.parse_args(argv)
  if args.host_devices > 1:  # must be set before jax is imported
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + f" --xla_force_host_platform_device_count={args.host_devices}")
  import jax

  from dynvla_jax.world import config as wconfig
  from dynvla_jax.world import dataset
  from dynvla_jax.world import generate
  cfg = wconfig.get_world_config(args.preset)
  if args.gen_batch:
    cfg = cfg.replace(gen_batch=args.gen_batch)
  fn = generate.batch_generator(cfg)
  keys, fams = dataset.scene_keys(cfg, "train", 0, cfg.gen_batch * (args.batches + 1))
  b = cfg.gen_batch
  t0 = time.perf_counter()
  jax.block_until_ready(fn(keys[:b], fams[:b]))
  compile_s = time.perf_counter() - t0
  r0 = resource.getrusage(resource.RUSAGE_SELF)
  t0 = time.perf_counter()
  for i in range(1, args.batches + 1):
    out = fn(keys[i * b:(i + 1) * b], fams[i * b:(i + 1) * b])
  jax.block_until_ready(out)
  dt = time.perf_counter() - t0
  r1 = resource.getrusage(resource.RUSAGE_SELF)
  cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
  n = b * args.batches
  print(json.dumps({
      "benchmark": "world_throughput", "preset": args.preset, "samples": n, "gen_batch": b,
      "samples_per_s": n / dt, "ms_per_sample": 1000 * dt / n, "compile_s": compile_s,
      # CPU seconds per sample: robust to other processes sharing the cores (wall time is not).
      "cpu_ms_per_sample": 1000 * cpu / n, "cpu_utilization": cpu / dt,
      "image_hw": [cfg.image_height, cfg.image_width], "num_images": cfg.num_images,
      "bev_hw": [cfg.bev_height, cfg.bev_width], "num_bev": cfg.num_bev,
      "host_devices": len(jax.local_devices()), "cpu_count": os.cpu_count(), "load_avg_1m": os.getloadavg()[0], "jax": jax.__version__,
      "machine": platform.machine(),
  }, indent=1))


if __name__ == "__main__":
  main()
