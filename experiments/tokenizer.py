"""Stage 1, the Dynamics Tokenizer: train on the world, evaluate on val, write summary.json and figures.

    python -m experiments.tokenizer --preset small --workdir runs/small/tokenizer
    python -m experiments.tokenizer --preset tiny --workdir /tmp/tok --steps 40 model.decouple=false

Presets: tiny, small (CPU demo), base (one GPU), paper (Appendix B). Any config field can be overridden
as key=value (dotted, e.g. optim.peak_lr=3e-4, or an unambiguous leaf name, e.g. hidden=192). Rerunning
on an existing workdir resumes from its latest checkpoint; --overwrite starts afresh.

The perceptual term: --perceptual ssim (default) | lpips | none; LPIPS (the paper's) needs
--lpips-weights W, a file converted by `python -m experiments.convert_lpips` (given alone, W selects
LPIPS). `--perceptual lpips` without weights is an error.
"""

from __future__ import annotations

import json
import sys

from dynvla_jax.stages import tokenizer
from dynvla_jax.train import config as config_lib


def _add_arguments(parser):
  parser.add_argument("--compare", nargs="*", default=[],
                      help="other tokenizer workdirs to overlay in figures/codes.png (e.g. decouple off)")
  parser.add_argument("--perceptual", choices=("ssim", "lpips", "none"), default=None,
                      help="perceptual image loss (loss.perceptual_kind; default: the preset's, ssim)")
  parser.add_argument("--lpips-weights", default=None,
                      help="LPIPS weights .npz from experiments.convert_lpips (loss.lpips_weights)")


def main(argv=None) -> int:
  args = config_lib.parse_cli(argv, tokenizer.PRESETS, description=__doc__, add_arguments=_add_arguments)
  try:
    config = tokenizer.perceptual_from_flags(args.config, args.extra["perceptual"], args.extra["lpips_weights"])
  except ValueError as e:
    raise SystemExit(f"experiments.tokenizer: error: {e}") from None
  summary = tokenizer.main(config, args.workdir, overwrite=args.overwrite,
                           compare=tuple(args.extra["compare"]), mesh=args.mesh)
  print(json.dumps({k: summary[k] for k in ("image", "bev", "codes") if k in summary}, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
