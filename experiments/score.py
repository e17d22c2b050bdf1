"""PDM Score of the reference planners on the world's test split (the synthetic navtest).

  python -m experiments.score --preset {tiny,small,base,paper} --workdir DIR [--num-samples N]
      [--cache-dir C] [--seed S] [field=value ...]

Scores the expert ("Human"), constant velocity, stand still and the noisy expert; prints the table in
the paper's format (NC, DAC, TTC, C, EP, PDMS, %) overall and PDMS per scenario family, and writes
DIR/summary.json (every metric per method, overall and per family) and DIR/table.md.
"""

from __future__ import annotations

import argparse

from dynvla_jax.cli import parse_overrides
from dynvla_jax.metrics import score_baselines
from dynvla_jax.world import config as wconfig


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--preset", default="small", choices=wconfig.PRESETS)
  ap.add_argument("--workdir", required=True)
  ap.add_argument("--num-samples", type=int, default=None, help="default: the whole test split")
  ap.add_argument("--cache-dir", default=None, help="on-disk cache of generated shards")
  ap.add_argument("--seed", type=int, default=0, help="noise of the noisy expert")
  ap.add_argument("overrides", nargs="*", help="WorldConfig field=value")
  args = ap.parse_args(argv)
  cfg = wconfig.get_world_config(args.preset, **parse_overrides(args.overrides, wconfig.WorldConfig))
  out = score_baselines.main(cfg, args.workdir, num_samples=args.num_samples, cache_dir=args.cache_dir,
                             seed=args.seed)
  print(out["table"])
  print()
  print(out["family_table"])
  print(f"\nwrote {args.workdir}/summary.json and table.md")


if __name__ == "__main__":
  main()
