"""One stage of the pipeline in a process of its own: what the parallel runner (``--jobs 2``) starts.

    python -m dynvla_jax.stages.pipeline_stage --preset small --workdir runs/small --stage sft_none \
        --result runs/small/logs/sft_none.result.json [--mesh SPEC] [-- stage.key=value ...]

It runs the stage's function on the same context the in-process runner would build and writes the
stage's result (the JSON pipeline.json records) to ``--result``; the parent process owns pipeline.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from dynvla_jax import files
from dynvla_jax.stages import pipeline


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--preset", required=True, choices=pipeline.PRESETS)
  ap.add_argument("--workdir", required=True)
  ap.add_argument("--stage", required=True, choices=pipeline.STAGE_NAMES)
  ap.add_argument("--result", required=True, help="where the stage's result JSON goes")
  ap.add_argument("--mesh", default="")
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
