"""Fit the FAST action tokenizer (DynVLA App. B; Pertsch et al. 2025) and measure its round trip.

  python -m experiments.fast --preset tiny --workdir runs/tiny/fast

Kept thin on purpose: parse flags, build the config, call ``dynvla_jax.actions.experiment.main``.
"""

from __future__ import annotations

import argparse
import json

from dynvla_jax.actions import experiment, fast


def _floats(text: str) -> tuple[float, ...]:
  return tuple(float(v) for v in text.split(",") if v.strip())


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--preset", required=True, choices=fast.PRESETS, help="FAST and world preset")
  p.add_argument("--workdir", required=True, help="output directory")
  p.add_argument("--source", choices=experiment.SOURCES, default="world",
                 help="trajectories from the world dataset (default) or the synthetic kinematic stand-in")
  p.add_argument("--scale", type=float, default=None, help="default scale (FastConfig.scale)")
  p.add_argument("--scales", type=_floats, default=None, help="comma-separated scales to measure")
  p.add_argument("--representation", choices=fast.REPRESENTATIONS, default=None)
  p.add_argument("--vocab-size", type=int, default=None)
  p.add_argument("--no-bpe", action="store_true",
                 help="skip the BPE step: one token per DCT symbol (FastConfig.bpe=False)")
  p.add_argument("--dim-scale", type=_floats, default=None,
                 help="comma-separated per-dimension multipliers of the scale (FastConfig.dim_scale)")
  p.add_argument("--num-train", type=int, default=None, help="default: the world preset's num_train")
  p.add_argument("--num-test", type=int, default=None, help="default: the world preset's num_test")
  p.add_argument("--world-cache", default=None, help="world shard cache directory (read, filled if missing)")
  p.add_argument("--compare", action="store_true", help="also run the representation study")
  p.add_argument("--overwrite", action="store_true", help="replace an existing run in --workdir")
  return p.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
  args = parse_args(argv)
  fast_overrides = {k: v for k, v in (("scale", args.scale), ("representation", args.representation),
                                      ("vocab_size", args.vocab_size), ("dim_scale", args.dim_scale))
                    if v is not None}
  if args.no_bpe:
    fast_overrides["bpe"] = False
  overrides = {k: v for k, v in (("source", args.source), ("num_train", args.num_train),
                                 ("num_test", args.num_test), ("scales", args.scales),
                                 ("compare", args.compare), ("world_cache_dir", args.world_cache))
               if v is not None}
  config = experiment.get_experiment_config(args.preset, **overrides)
  if fast_overrides:
    config = config.replace(fast=config.fast.replace(**fast_overrides))
  summary = experiment.main(config, args.workdir, overwrite=args.overwrite)
  d = summary["default"]
  print(json.dumps({"default_scale": summary["default_scale"], "tokens_mean": d["tokens_mean"],
                    "tokens_max": d["tokens_max"], "ade_m": d["ade_m"], "max_error_m": d["max_error_m"],
                    "targets": summary["targets"]}, indent=2))


if __name__ == "__main__":
  main()
