"""Stage 3, RFT with GRPO: fine-tune a finished SFT policy on the PDM Score, evaluate on the test split.

    python -m experiments.rft --preset small --workdir runs/small/rft_dynamics --sft runs/small/sft_dynamics
    python -m experiments.rft --preset tiny --workdir /tmp/rft --sft /tmp/sft --steps 10 --group 4

Presets: tiny, small (CPU demo), base (one GPU), paper (Appendix B: peak lr 2e-6, 500 warm-up steps,
batch 6 x gradient accumulation 6, KL 1e-3). ``--group G`` sets the samples per context. Any config
field can be overridden as key=value (e.g. grpo.beta=0, inner_updates=2, optim.peak_lr=1e-5).
Rerunning on an existing workdir resumes; --overwrite starts afresh. summary.json holds the test PDMS
and sub-scores, ADE and validity beside the SFT run's.
"""

from __future__ import annotations

import json
import sys

from dynvla_jax.stages import rft
from dynvla_jax.train import config as config_lib


def _add_arguments(parser):
  parser.add_argument("--sft", default=None, help="the finished SFT workdir to start from (data.sft_dir)")
  parser.add_argument("--group", type=int, default=None, help="G, sequences sampled per context")


def parse(argv=None) -> config_lib.CliArgs:
  args = config_lib.parse_cli(argv, rft.PRESETS, description=__doc__, add_arguments=_add_arguments)
  over = {}
  if args.extra.get("sft") is not None:
    over["data.sft_dir"] = args.extra["sft"]
  if args.extra.get("group") is not None:
    over["grpo.group"] = args.extra["group"]
  cfg = config_lib.override(args.config, over) if over else args.config
  return config_lib.CliArgs(config=cfg, preset=args.preset, workdir=args.workdir, overwrite=args.overwrite,
                            extra=args.extra, mesh=args.mesh)


def main(argv=None) -> int:
  args = parse(argv)
  summary = rft.main(args.config, args.workdir, overwrite=args.overwrite, mesh=args.mesh)
  keys = ("method", "overall", "validity", "format_validity", "sft")
  print(json.dumps({k: summary[k] for k in keys if k in summary}, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
