"""One process of a multi-host run on CPU, for ``test_multi_device.py`` (not collected: no ``test_`` prefix).

    python tests/sharding/multi_process_run.py WORKDIR MESH STEPS [--reference]

Trains the small linear task of ``linear_task.py`` through ``loop.train`` on mesh ``MESH``
(resuming WORKDIR's checkpoint if there is one) and prints one JSON line: this process's index, the
device counts, the batch rows it built and the losses of the steps it ran. The environment says how
many processes there are (``DYNVLA_COORDINATOR`` / ``DYNVLA_NUM_PROCESSES`` / ``DYNVLA_PROCESS_ID``) and
``XLA_FLAGS`` how many CPU devices each one has; cross-process collectives go through gloo.
``--reference`` also trains the whole run on this process's first device (in WORKDIR/one).
"""

import dataclasses
import json
import os
import sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

import jax  # noqa: E402

jax.config.update("jax_cpu_collectives_implementation", "gloo")

from dynvla_jax.train import config as config_lib  # noqa: E402
from dynvla_jax.train import loop  # noqa: E402
from dynvla_jax.train import sharding  # noqa: E402


def main(argv):
  workdir, spec, steps = argv[0], argv[1], int(argv[2])
  sharding.initialize_distributed()
  from tests.sharding import linear_task

  optim = config_lib.OptimConfig(peak_lr=1e-2, warmup_steps=1, decay_steps=4)
  cfg = config_lib.LoopConfig(steps=steps, batch_size=16, log_every=1, ckpt_every=2, progress=False)
  task = linear_task.make_task()
  rows = []
  local = task.local_batch
  task = dataclasses.replace(task, local_batch=lambda s, r: (rows.append((r.start, r.stop)), local(s, r))[1])
  loop.prepare_workdir(workdir, None)
  result = loop.train(task, optim, cfg, workdir, mesh=sharding.make_mesh(spec))
  out = {"process": jax.process_index(), "processes": jax.process_count(), "devices": jax.device_count(),
         "rows": sorted(set(rows)), "start": result.start_step, "losses": [r["loss"] for r in result.rows]}
  if "--reference" in argv:
    ref = loop.train(linear_task.make_task(), optim, cfg, os.path.join(workdir, "one"),
                     mesh=sharding.make_mesh(devices=jax.devices()[:1]))
    out["reference"] = [r["loss"] for r in ref.rows]
  print(json.dumps(out), flush=True)


if __name__ == "__main__":
  main(sys.argv[1:])
