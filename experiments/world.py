"""Dataset preview of the procedural world.

  python -m experiments.world --preset {tiny,small,base,paper} --workdir DIR [--split test]
      [--num-samples N] [--cache-dir C] [--per-family K] [field=value ...]

Writes DIR/contact_sheet.png, DIR/summary.json and DIR/config.json. Any WorldConfig field can be
overridden, e.g. ``k_max=2 image_height=96``.
"""

from __future__ import annotations

import argparse
import json

from dynvla_jax.cli import add_world_arguments, world_config
from dynvla_jax.world import config as wconfig
from dynvla_jax.world import preview


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  add_world_arguments(ap)
  ap.add_argument("--split", default="test", choices=wconfig.SPLITS)
  ap.add_argument("--per-family", type=int, default=1, help="contact-sheet rows per family")
  args = ap.parse_args(argv)
  cfg = world_config(args)
  stats = preview.main(cfg, args.workdir, split=args.split, num_samples=args.num_samples,
                       cache_dir=args.cache_dir, preview_per_family=args.per_family)
  print(json.dumps({k: stats[k] for k in ("num_samples", "samples_per_family", "leader_brakes_share",
                                          "generation")}, indent=1))
  print(f"wrote {args.workdir}/contact_sheet.png, summary.json, config.json")


if __name__ == "__main__":
  main()
