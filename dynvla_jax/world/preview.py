"""``python -m experiments.world``: the dataset preview (contact sheet) and statistics of a split.

Writes DIR/contact_sheet.png (per family: the clip's camera frames, BEV maps and a top-down plot of
the expert trajectory with the agents), DIR/summary.json (samples per family, ego speed distribution,
share of samples whose leader brakes, lane changes, stops, commands, light states, agents per type,
generation throughput) and DIR/config.json (the resolved world config).
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from dynvla_jax.world import config as wconfig
from dynvla_jax.world import dataset
from dynvla_jax.world import scenario
from dynvla_jax.world import schema


def _percentiles(x: np.ndarray) -> dict[str, float]:
  q = np.percentile(x, [5, 25, 50, 75, 95])
  return {"mean": float(np.mean(x)), "std": float(np.std(x)), "p5": float(q[0]), "p25": float(q[1]),
          "p50": float(q[2]), "p75": float(q[3]), "p95": float(q[4])}


def statistics(batch: schema.Sample) -> dict:
  """Dataset statistics of a batch of samples (numpy)."""
  fam = np.asarray(batch.family)
  speed = np.asarray(batch.ego_state[:, 0])
  traj = np.asarray(batch.trajectory)
  scene = batch.scene
  valid = np.asarray(scene.agent_valid)
  brake = np.asarray(scene.agent_brake)
  kinds = np.asarray(scene.agent_type)
  leader = scenario.SLOT_LEADER
  leader_brakes = valid[:, 0, leader] & brake[:, :, leader].any(axis=1)
  # Expert behaviour over the 4 s plan.
  step = np.diff(np.concatenate([np.zeros_like(traj[:, :1, :2]), traj[:, :, :2]], axis=1), axis=1)
  seg_speed = np.linalg.norm(step, axis=-1) / wconfig.TRAJ_DT
  stops = seg_speed.min(axis=1) < 0.5
  lane_change = (np.abs(traj[:, -1, 1]) > 2.0) & (np.abs(traj[:, -1, 2]) < 0.35)
  turns = np.abs(traj[:, -1, 2]) > 0.6
  light = np.asarray(scene.light[:, 0])
  per_family = {}
  for i, name in enumerate(wconfig.FAMILIES):
    m = fam == i
    if not m.any():
      continue
    per_family[name] = {
        "samples": int(m.sum()),
        "ego_speed_mean": float(speed[m].mean()),
        "progress_4s_mean_m": float(np.linalg.norm(traj[m, -1, :2], axis=-1).mean()),
        "leader_brakes_share": float(leader_brakes[m].mean()),
        "expert_stops_share": float(stops[m].mean()),
        "expert_lane_change_share": float(lane_change[m].mean()),
        "expert_turn_share": float(turns[m].mean()),
    }
  agents_valid = valid[:, 0, :]
  return {
      "num_samples": int(fam.shape[0]),
      "samples_per_family": {n: int((fam == i).sum()) for i, n in enumerate(wconfig.FAMILIES) if (fam == i).any()},
      "ego_speed_mps": _percentiles(speed),
      "ego_speed_histogram": {"edges_mps": list(range(0, 22, 2)),
                              "counts": np.histogram(speed, bins=np.arange(0, 22, 2))[0].tolist()},
      "leader_brakes_share": float(leader_brakes.mean()),
      "expert_stops_share": float(stops.mean()),
      "expert_lane_change_share": float(lane_change.mean()),
      "expert_turn_share": float(turns.mean()),
      "command_share": {c: float((np.asarray(batch.command) == i).mean()) for i, c in enumerate(schema.COMMANDS)},
      "light_state_share_at_t": {s: float((light == i).mean()) for i, s in enumerate(schema.LIGHT_STATES)},
      "agents_per_scene": {t: float((agents_valid & (kinds == i)).sum(axis=1).mean())
                           for i, t in enumerate(schema.AGENT_TYPES)},
      "per_family": per_family,
  }


def main(cfg: wconfig.WorldConfig, workdir: str, split: str = "test", num_samples: int | None = None,
         cache_dir: str | None = None, preview_per_family: int = 1) -> dict:
  """Generate ``num_samples`` of ``split`` (default: all), write the preview, statistics and config."""
  from dynvla_jax.viz import world as viz

  os.makedirs(workdir, exist_ok=True)
  n = cfg.split_size(split) if num_samples is None else num_samples
  if n < len(cfg.families):
    raise ValueError(f"num_samples: expected at least one per family (>= {len(cfg.families)}), got {n}")
  ds = dataset.WorldDataset(cfg, cache_dir)
  t0 = time.perf_counter()
  ds.batch(split, 0, min(cfg.gen_batch, n))  # compile (or read the cache) before timing
  t_compile = time.perf_counter() - t0
  t0 = time.perf_counter()
  batch = ds.batch(split, 0, n)
  t_gen = time.perf_counter() - t0
  stats = statistics(batch)
  stats["split"] = split
  stats["generation"] = {"samples_per_s": n / t_gen, "seconds": t_gen, "compile_seconds": t_compile,
                         "cached": cache_dir is not None}
  viz.contact_sheet(batch, os.path.join(workdir, "contact_sheet.png"), cfg, per_family=preview_per_family)
  with open(os.path.join(workdir, "summary.json"), "w") as f:
    json.dump(stats, f, indent=2)
  with open(os.path.join(workdir, "config.json"), "w") as f:
    json.dump(cfg.to_dict(), f, indent=2, default=list)
  return stats
