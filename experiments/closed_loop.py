"""Closed-loop driving in the world, scored as Bench2Drive (DynVLA's closed-loop benchmark).

    python -m experiments.closed_loop --preset small --workdir runs/small/closed_loop \\
        [--policy runs/small/sft_dynamics] [--methods expert,constant_velocity] [--no-gif] \\
        [--fallback stand_still|brake] [--policy-name NAME] [field=value ...]
    python -m experiments.closed_loop --preset tiny --workdir /tmp/cl routes_per_family=1

Drives the held-out routes (``routes_per_family`` per scenario family, keys disjoint from the world's
splits) with the privileged expert, constant velocity and, with --policy, a trained SFT / RFT (or
ego_mlp) workdir, replanning every ``replan_s``; writes DIR/summary.json (Driving Score, Success Rate,
success per ability and per family, infractions, per-route records, for every row), DIR/table.md
(the paper-style Bench2Drive table) and DIR/routes_<method>.gif. Any ClosedLoopConfig field can be
overridden as field=value (e.g. duration_s=20 route_length_m=80 replan_s=1.0).
"""

from __future__ import annotations

import argparse
import sys

from dynvla_jax import closed_loop
from dynvla_jax.cli import parse_overrides


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--preset", default="small", choices=closed_loop.PRESETS)
  ap.add_argument("--workdir", required=True)
  ap.add_argument("--policy", default=None, help="a trained SFT / RFT / ego_mlp workdir (default: baselines only)")
  ap.add_argument("--policy-name", default=None, help="the policy row's name in the table")
  ap.add_argument("--methods", default=",".join(closed_loop.BASELINES),
                  help=f"comma-separated baseline rows from {closed_loop.BASELINES} ('' for none)")
  ap.add_argument("--fallback", default="stand_still", help="plan of an invalid policy output (stand_still, brake)")
  ap.add_argument("--no-gif", action="store_true", help="skip the animations")
  ap.add_argument("overrides", nargs="*", help="ClosedLoopConfig field=value")
  args = ap.parse_args(argv)
  try:
    cfg = closed_loop.get_config(args.preset, **parse_overrides(args.overrides, closed_loop.ClosedLoopConfig))
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    summary = closed_loop.run(cfg, args.workdir, args.policy, methods=methods, policy_name=args.policy_name,
                              fallback=args.fallback, gif=not args.no_gif)
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(closed_loop.table_markdown(summary))
  print(f"\nwrote {args.workdir}/summary.json and table.md")
  return 0


if __name__ == "__main__":
  sys.exit(main())
