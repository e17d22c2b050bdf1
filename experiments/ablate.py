"""The paper's ablation studies: train what a study needs (reusing finished runs), evaluate, write its table.

    python -m experiments.ablate --study horizon --preset small --workdir runs/small
    python -m experiments.ablate --study tokens|tokenizer|cot --preset small --workdir runs/small
    python -m experiments.ablate --study cot --preset tiny --workdir /tmp/pipe --runs sft_none sft_meta
    python -m experiments.ablate --study seeds --preset small --workdir runs/small [--seeds 0 1 2]

WORKDIR is a pipeline workdir (``python -m experiments.pipeline``): its tokenizer, FAST tokenizer, scene
cache and SFT runs are reused and anything missing is trained. Writes WORKDIR/ablations/<study>.md and
.json. Overrides as in the pipeline: stage.key=value (e.g. sft.loop.steps=500, tokenizer.loop.steps=400).
"""

from __future__ import annotations

import argparse
import sys

from dynvla_jax.stages import ablate, pipeline


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--study", required=True, choices=ablate.STUDIES)
  ap.add_argument("--preset", default="small", choices=pipeline.PRESETS)
  ap.add_argument("--workdir", required=True, help="a pipeline workdir (shared runs are reused)")
  ap.add_argument("--runs", nargs="+", default=None, help="only these rows (run names)")
  ap.add_argument("--seeds", nargs="+", type=int, default=None,
                  help=f"policy-training seeds of --study seeds (default {' '.join(map(str, ablate.DEFAULT_SEEDS))})")
  ap.add_argument("overrides", nargs="*", help="stage.key=value")
  args = ap.parse_args(argv)
  result = ablate.run(args.study, args.preset, args.workdir, overrides=args.overrides, only=args.runs,
                       seeds=args.seeds)
  print(result["table"])
  return 0


if __name__ == "__main__":
  sys.exit(main())
