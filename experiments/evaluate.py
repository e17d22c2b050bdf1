"""Trained policies on the test split beside the reference planners, in the paper's table format.

    python -m experiments.evaluate --preset small --workdir runs/small/eval \
        --policy runs/small/sft_dynamics runs/small/rft_dynamics --ego-mlp runs/small/ego_mlp

Per row: NC, DAC, TTC, C, EP, PDMS (%) overall and per scenario family, ADE, the 3 s collision rate,
format validity and per-sample latency at batch 1; baselines: the expert ("Human"), constant velocity
and constant brake, plus the ego-status MLP when --ego-mlp names its run. Writes DIR/table.md,
DIR/summary.json, DIR/figures/families.png and DIR/figures/planning.png.
"""

from __future__ import annotations

import argparse
import sys

from dynvla_jax.stages import evaluate
from dynvla_jax.world import config as wconfig


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--preset", default="small", choices=wconfig.PRESETS, help="the policies' world preset")
  ap.add_argument("--workdir", required=True, help="where the table, summary and figures go")
  ap.add_argument("--policy", nargs="+", required=True, help="finished SFT or RFT workdirs")
  ap.add_argument("--ego-mlp", default="", help="a finished python -m experiments.ego_mlp workdir")
  ap.add_argument("--num-samples", type=int, default=0, help="test scenes (default: the whole split)")
  ap.add_argument("--cache-dir", default="", help="the world's scene cache")
  ap.add_argument("--no-figures", action="store_true")
  ap.add_argument("--fast-decoding", choices=("strict", "relaxed"), default=None,
                  help="FAST ids of a wrong symbol count: invalid (strict) or cut / zero-padded (relaxed, "
                       "openpi's pi0-FAST decoding); default: each policy's own eval.relaxed_fast")
  ap.add_argument("--cot-oracle", action="store_true",
                  help="also plan each Dynamics-CoT policy from the true dynamics tokens and from another "
                       "scene's (does the CoT inform the actions?)")
  args = ap.parse_args(argv)
  relaxed = None if args.fast_decoding is None else args.fast_decoding == "relaxed"
  summary = evaluate.main(args.preset, args.workdir, args.policy, ego_mlp=args.ego_mlp,
                          num_test=args.num_samples, world_cache_dir=args.cache_dir,
                          figures=not args.no_figures, relaxed_fast=relaxed, oracle=args.cot_oracle)
  print(summary["table"])
  return 0


if __name__ == "__main__":
  sys.exit(main())
