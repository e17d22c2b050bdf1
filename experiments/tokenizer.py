"""Stage 1, the Dynamics Tokenizer: train on the world, evaluate on val, write summary.json and figures.

    python -m experiments.tokenizer --preset small --workdir runs/small/tokenizer
    python -m experiments.tokenizer --preset tiny --workdir /tmp/tok --steps 40 model.decouple=false

Presets: tiny, small (CPU demo), base (one GPU), paper (Appendix B). Any config field can be overridden
as key=value (dotted, e.g. optim.peak_lr=3e-4, or an unambiguous leaf name, e.g. hidden=192). Rerunning
on an existing workdir resumes from its latest checkpoint; --overwrite starts afresh.
"""

from __future__ import annotations

import json
import sys

from dynvla_jax.stages import tokenizer
from dynvla_jax.train import config as config_lib


def _add_arguments(parser):
  parser.add_argument("--compare", nargs="*", default=[],
                      help="other tokenizer workdirs to overlay in figures/codes.png (e.g. decouple off)")


def main(argv=None) -> int:
  args = config_lib.parse_cli(argv, tokenizer.PRESETS, description=__doc__, add_arguments=_add_arguments)
  summary = tokenizer.main(args.config, args.workdir, overwrite=args.overwrite,
                           compare=tuple(args.extra["compare"]))
  print(json.dumps({k: summary[k] for k in ("image", "bev", "codes") if k in summary}, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
