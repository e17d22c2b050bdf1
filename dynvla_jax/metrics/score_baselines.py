"""``python -m experiments.score``: the reference planners scored on the synthetic navtest.

The rows of the paper's NAVSIM table that need no training: the expert ("Human"; on NAVSIM 94.8
PDMS), constant velocity (NAVSIM 20.6), standing still and the expert with Gaussian noise on every pose.
"""

from __future__ import annotations

import json
import os
import time

import jax

from dynvla_jax.metrics import baselines
from dynvla_jax.metrics import table
from dynvla_jax.world import config as wconfig
from dynvla_jax.world import dataset

ROW_NAMES = {"expert": "Human (expert)", "constant_velocity": "Constant velocity", "stand_still": "Stand still",
             "noisy_expert": "Noisy expert", "constant_brake": "Constant brake (3 m/s^2)"}


def main(cfg: wconfig.WorldConfig, workdir: str, num_samples: int | None = None, cache_dir: str | None = None,
         seed: int = 0) -> dict:
  os.makedirs(workdir, exist_ok=True)
  n = cfg.num_test if num_samples is None else num_samples
  t0 = time.perf_counter()
  sample = dataset.WorldDataset(cfg, cache_dir).batch("test", 0, n)
  t_data = time.perf_counter() - t0
  plans = baselines.baseline_plans(sample, jax.random.PRNGKey(seed))
  results, t_score = {}, {}
  for method in baselines.METHODS:
    t0 = time.perf_counter()
    results[method] = baselines.evaluate(jax.device_get(plans[method]), sample)
    t_score[method] = time.perf_counter() - t0
  rows = {ROW_NAMES[m]: r["overall"] for m, r in results.items()}
  tab = table.pdms_table(rows, title=f"PDM Score on the synthetic navtest ({n} scenes, preset "
                                     f"{_preset_name(cfg)})")
  fam = table.family_table({ROW_NAMES[m]: r["per_family"] for m, r in results.items()})
  summary = {"num_samples": n, "methods": results, "seconds": {"data": t_data, "scoring": t_score},
             "world_config": cfg.to_dict()}
  with open(os.path.join(workdir, "summary.json"), "w") as f:
    json.dump(summary, f, indent=2, default=list)
  with open(os.path.join(workdir, "table.md"), "w") as f:
    f.write(tab + "\n\nPDMS per scenario family (%)\n\n" + fam + "\n")
  return {"summary": summary, "table": tab, "family_table": fam}


def _preset_name(cfg: wconfig.WorldConfig) -> str:
  for name in wconfig.PRESETS:
    base = wconfig.get_world_config(name)
    if (base.image_height, base.image_width) == (cfg.image_height, cfg.image_width):
      return name
  return "custom"
