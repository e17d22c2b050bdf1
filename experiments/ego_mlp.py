"""NAVSIM's Ego Status MLP baseline: train on the world's ego states, score the test split (PDM Score).

    python -m experiments.ego_mlp --preset small --workdir runs/small/ego_mlp
    python -m experiments.ego_mlp --preset tiny --workdir /tmp/ego --steps 400 hidden=256 num_train=512

Presets: tiny (seconds), small (CPU demo, under 3 minutes), base (one GPU), debug (= tiny). Any config
field can be overridden as key=value (dotted, e.g. optim.peak_lr=3e-4, or an unambiguous leaf name, e.g.
num_train=4096). Rerunning on an existing workdir resumes from its latest checkpoint; --overwrite starts
afresh. Prints the overall PDMS and sub-scores (percent) next to constant velocity on the same samples.
"""

from __future__ import annotations

import sys

from dynvla_jax.metrics import table
from dynvla_jax.stages import ego_mlp
from dynvla_jax.train import config as config_lib


def main(argv=None) -> int:
  args = config_lib.parse_cli(argv, ego_mlp.PRESETS, description=__doc__)
  summary = ego_mlp.main(args.config, args.workdir, overwrite=args.overwrite, mesh=args.mesh)
  o, cv, t = summary["overall"], summary["constant_velocity"], summary["training"]
  print(table.pdms_table({"Ego Status MLP": o, "Constant velocity": cv},
                         title=f"{args.preset} world, {summary['count']} test samples"))
  print(f"ADE {o['ade']:.2f} m, FDE {o['fde']:.2f} m (constant velocity: ADE {cv['ade']:.2f} m, "
        f"FDE {cv['fde']:.2f} m); {t['steps']} steps, {t['total_seconds']:.0f} s; "
        f"summary in {args.workdir}/summary.json")
  return 0


if __name__ == "__main__":
  sys.exit(main())
