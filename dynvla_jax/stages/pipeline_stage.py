"""One stage of the pipeline in a process of its own: what the parallel runner (``--jobs 2``) starts.

    python -m dynvla_jax.stages.pipeline_stage --preset small --workdir runs/small --stage sft_none \
        --result runs/small/logs/sft_none.result.json [--mesh SPEC] [--cpus 0] [-- stage.key=value ...]

It runs the stage's function on the same context the in-process runner would build and writes the
stage's result (the JSON pipeline.json records) to ``--result``; the parent process owns pipeline.json.
``--cpus`` pins the process to those CPUs before JAX starts, so XLA sizes its thread pool to them (the
runner gives each of two stages side by side a core of its own: see ``pipeline.PARALLEL_THROUGHPUT``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def pin_cpus(spec: str) -> set[int]:
  """Pin this process (and the threads it starts from now on) to the CPUs of ``spec`` ("0" or "0,1")."""
  try:
    cpus = {int(c) for c in spec.split(",")}
  except ValueError:
    raise ValueError(f"--cpus: expected comma-separated CPU ids such as 0,1, got {spec!r}") from None
  allowed = os.sched_getaffinity(0)
  if not cpus or not cpus <= allowed:
    raise ValueError(f"--cpus {spec}: expected ids among this process's CPUs {sorted(allowed)}")
  os.sched_setaffinity(0, cpus)
  return cpus


def main(argv=None) -> int:
  argv = sys.argv[1:] if argv is None else list(argv)
  # Before anything imports JAX: XLA reads the CPUs it may use when its CPU client starts.
  pre = argparse.ArgumentParser(add_help=False)
  pre.add_argument("--cpus", default="")
  cpus = pre.parse_known_args(argv)[0].cpus
  if cpus:
    pin_cpus(cpus)
  from dynvla_jax import files
  from dynvla_jax.stages import pipeline

  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--preset", required=True, choices=pipeline.PRESETS)
  ap.add_argument("--workdir", required=True)
  ap.add_argument("--stage", required=True, choices=pipeline.STAGE_NAMES)
  ap.add_argument("--result", required=True, help="where the stage's result JSON goes")
  ap.add_argument("--mesh", default="")
  ap.add_argument("--cpus", default="", help="pin the process to these CPUs (e.g. 0 or 0,1)")
  ap.add_argument("overrides", nargs="*")
  args = ap.parse_args(argv)
  ctx = pipeline.Context(preset=args.preset, workdir=os.path.abspath(args.workdir),
                         overrides=pipeline.parse_overrides(args.overrides), mesh=args.mesh)
  stage = {s.name: s for s in pipeline.STAGES}[args.stage]
  result = stage.run(ctx)
  files.atomic_write_text(args.result, json.dumps(result))
  return 0


if __name__ == "__main__":
  sys.exit(main())
