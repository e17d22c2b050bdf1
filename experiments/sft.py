"""Stage 2, SFT on Dynamics CoT: build data, train the policy, evaluate PDMS on the test split.

    python -m experiments.sft --preset small --workdir runs/small/sft_dynamics --tokenizer runs/small/tokenizer
    python -m experiments.sft --preset small --workdir runs/small/sft_none --cot none
    python -m experiments.sft --preset tiny --workdir /tmp/sft --tokenizer /tmp/tok --steps 20 --horizon 1

Presets: tiny, small (CPU demo), base (one GPU), paper (Appendix B). ``--cot none`` trains the
"w/o CoT" model (actions only); ``--horizon K`` sets the dynamics steps of the CoT (default 2). Any
config field can be overridden as key=value (e.g. optim.peak_lr=3e-4, num_train=2048,
eval.constrained=true). Rerunning on an existing workdir resumes; --overwrite starts afresh.
"""

from __future__ import annotations

import json
import sys

from dynvla_jax.stages import sft
from dynvla_jax.train import config as config_lib


def _add_arguments(parser):
  parser.add_argument("--tokenizer", default=None, help="stage-1 tokenizer workdir (data.tokenizer_dir)")
  parser.add_argument("--cot", default=None, choices=sft.COT_MODES, help="chain of thought (default dynamics)")
  parser.add_argument("--horizon", type=int, default=None, help="K, dynamics steps in the CoT (default 2)")
  parser.add_argument("--fast", default=None, help="a saved FAST tokenizer directory (data.fast_dir)")


def parse(argv=None) -> config_lib.CliArgs:
  """parse_cli plus the stage's own flags folded into the config (so they are saved and resumed)."""
  args = config_lib.parse_cli(argv, sft.PRESETS, description=__doc__, add_arguments=_add_arguments)
  over = {}
  for flag, key in (("tokenizer", "data.tokenizer_dir"), ("cot", "cot"), ("horizon", "horizon"),
                    ("fast", "data.fast_dir")):
    if args.extra.get(flag) is not None:
      over[key] = args.extra[flag]
  cfg = config_lib.override(args.config, over) if over else args.config
  return config_lib.CliArgs(config=cfg, preset=args.preset, workdir=args.workdir, overwrite=args.overwrite,
                            extra=args.extra, mesh=args.mesh)


def main(argv=None) -> int:
  args = parse(argv)
  summary = sft.main(args.config, args.workdir, overwrite=args.overwrite, mesh=args.mesh)
  keys = ("method", "overall", "validity", "format_validity", "dynamics_accuracy", "constant_velocity",
          "latency_ms_batch1")
  print(json.dumps({k: summary[k] for k in keys if k in summary}, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
