"""Throughput of the batched PDM Score (trajectories scored per second), as the GRPO stage uses it.

DynVLA (seeds/000_4e724676378177d8.txt) fine-tunes with PDMS as the reward of every group rollout;
NAVSIM's reference scorer works scene by scene in Python + shapely. This benchmark scores G candidate
plans on each of S random scenes (curved multi-lane roads, 12 agent slots, 128 route points) with
``pdm.pdm_score_group`` -- simulation (LQR + bicycle) of every candidate and of each scene's reference,
then NC, DAC, TTC, comfort, EP, PDMS -- and reports the steady-state rate after compilation.

Run: ``python -m benchmarks.score_throughput [--scenes 64 --group 16 --repeats 10 --mode group|single]``;
prints one JSON object (``--mode single`` scores every row with ``pdm.pdm_score``, simulating its
reference too, as offline evaluation does). Not a test: numbers depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import numpy as np

from dynvla_jax.metrics import pdm, scenes


def main(argv: list[str] | None = None) -> dict:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--scenes", type=int, default=64, help="scenes per batch")
  ap.add_argument("--group", type=int, default=16, help="candidate plans per scene")
  ap.add_argument("--agents", type=int, default=12, help="agent slots per scene")
  ap.add_argument("--repeats", type=int, default=10, help="timed calls after the compiling one")
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--mode", choices=("group", "single"), default="group",
                  help="group: pdm_score_group (G plans per scene, one reference simulation per scene); "
                       "single: pdm_score on scenes x group rows, each simulating its own reference")
  args = ap.parse_args(argv)

  rng = np.random.default_rng(args.seed)
  scene, expert, ego = scenes.random_scenes(rng, args.scenes, max_agents=args.agents)
  noise = rng.normal(size=(args.scenes, args.group, 8, 3)) * np.array([0.6, 0.4, 0.04])
  noise *= np.linspace(0.0, 2.0, args.group)[None, :, None, None]  # from exact to very noisy
  candidates = (expert[:, None] + noise).astype(np.float32)
  if args.mode == "single":  # one row per candidate, the scene and reference repeated
    rep = lambda x: np.repeat(np.asarray(x), args.group, axis=0)
    scene, ego, expert = jax.tree.map(rep, scene), rep(ego), rep(expert)
    candidates = candidates.reshape((-1, 8, 3))
    score = pdm.pdm_score
  else:
    score = pdm.pdm_score_group
  scene = jax.device_put(scene)
  candidates, ego, expert = jax.device_put((candidates, ego, expert))

  t0 = time.perf_counter()
  out = jax.block_until_ready(score(candidates, ego, scene, expert))
  compile_s = time.perf_counter() - t0
  times = []
  for _ in range(args.repeats):
    t = time.perf_counter()
    out = jax.block_until_ready(score(candidates, ego, scene, expert))
    times.append(time.perf_counter() - t)
  batch = args.scenes * args.group
  med = float(np.median(times))
  report = {
      "trajectories_per_s": round(batch / med, 1),
      "mode": args.mode,
      "batch": batch,
      "scenes": args.scenes,
      "group": args.group,
      "agents": args.agents,
      "seconds_per_batch_median": round(med, 4),
      "seconds_per_batch_min": round(float(np.min(times)), 4),
      "trajectories_per_s_best": round(batch / float(np.min(times)), 1),
      "first_call_s_incl_compile": round(compile_s, 2),
      "repeats": args.repeats,
      "mean_pdms": round(float(np.mean(out.pdms)), 4),
      "backend": jax.default_backend(),
      "device": str(jax.devices()[0]),
      "cpu_count": os.cpu_count(),
      "load_average_1m": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
      "jax": jax.__version__,
      "python": platform.python_version(),
  }
  print(json.dumps(report))
  return report


if __name__ == "__main__":
  main()
