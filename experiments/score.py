"""PDM Score of the reference planners on the world's test split (the synthetic navtest).

  python -m experiments.score --preset {tiny,small,base,paper} --workdir DIR [--num-samples N]
      [--cache-dir C] [--seed S] [field=value ...]

Scores the expert ("Human"), constant velocity, stand still and the noisy expert; prints the table in
the paper's format (NC, DAC, TTC, C, EP, PDMS, %) overall and PDMS per scenario family, and writes
DIR/summary.json (every metric per method, overall and per family) and DIR/table.md.
"""

from __future__ import annotations

import argparse

from dynvla_jax.cli import add_world_arguments, world_config
from dynvla_jax.metrics import score_baselines


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  add_world_arguments(ap, num_samples_help="default: the whole test split")
  ap.add_argument("--seed", type=int, default=0, help="noise of the noisy expert")
  args = ap.parse_args(argv)
  cfg = world_config(args)
  out = score_baselines.main(cfg, args.workdir, num_samples=args.num_samples, cache_dir=args.cache_dir,
                             seed=args.seed)
  print(out["table"])
  print()
  print(out["family_table"])
  print(f"\nwrote {args.workdir}/summary.json and table.md")


if __name__ == "__main__":
  main()
