"""The whole method on the built-in world, one command: what ``make run`` runs.

    python -m experiments.pipeline --preset small --workdir runs/small
    python -m experiments.pipeline --preset tiny --workdir /tmp/pipe
    python -m experiments.pipeline --preset small --workdir runs/small sft.optim.peak_lr=2e-3
    python -m experiments.pipeline --preset small --workdir runs/small --stages evaluation report
    python -m experiments.pipeline --preset small --workdir runs/small --jobs 1   # one stage at a time

Stages: world preview, tokenizer, FAST fit, dynamics-token caching, SFT (--cot none and dynamics), the
ego-status MLP, RFT on both SFT runs, evaluation, report (WORKDIR/report.md, WORKDIR/summary.json).
Rerunning skips finished stages and resumes an interrupted one. With --jobs 2 (the default on the CPU
presets) a stage starts as soon as the stages it reads have finished, two at a time, each in its own
process logging to WORKDIR/logs/<stage>.log. Overrides are stage.key=value
(stages: world, tokenizer, sft, sft_none, sft_dynamics, ego_mlp, rft, rft_none, rft_dynamics).
"""

from __future__ import annotations

import argparse
import json
import sys

from dynvla_jax.stages import pipeline


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--preset", default="small", choices=pipeline.PRESETS)
  ap.add_argument("--workdir", required=True)
  ap.add_argument("--stages", nargs="+", default=None, choices=pipeline.STAGE_NAMES,
                  help="run only these stages (default: all, in order)")
  ap.add_argument("--mesh", default="", help="device mesh of the training stages, e.g. data=4,fsdp=2")
  ap.add_argument("--jobs", type=int, default=None,
                  help="stages run at once, each in its own process once the stages it reads have finished "
                       "(default: 2 at tiny and small on CPU, 1 at base and paper, where one stage has the "
                       "whole accelerator); 1 runs them one after another in this process")
  ap.add_argument("overrides", nargs="*", help="stage.key=value, e.g. tokenizer.loop.steps=400")
  args = ap.parse_args(argv)
  from dynvla_jax.train import sharding
  several_hosts = sharding.distributed_settings() is not None
  jobs = args.jobs if args.jobs is not None else 1 if several_hosts else pipeline.default_jobs(args.preset)
  if several_hosts and jobs > 1:
    ap.error(f"--jobs {jobs}: parallel stages run as separate processes on one host; with several hosts "
             "(the DYNVLA_* variables are set) use --jobs 1")
  sharding.initialize_distributed()  # several hosts: from the DYNVLA_* variables (README, Scaling)
  summary = pipeline.run(args.preset, args.workdir, overrides=args.overrides, stages=args.stages,
                         mesh=args.mesh, jobs=jobs)
  if summary.get("pdms"):
    print(json.dumps({"pdms": summary["pdms"], "findings": summary.get("findings", [])}, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
