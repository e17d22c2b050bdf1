"""What glibc's malloc tunables (``dynvla_jax.hostenv``) do to a CPU train step.

    python -m benchmarks.host_malloc [--preset small] [--cot dynamics|none] [--rounds 3] [--steps 20]

Times the jitted SFT train step of the preset (its model, loss and optimizer; synthetic batches of its
shapes, so no world data is needed) in child processes, alternately with ``hostenv.TUNABLES`` and
with glibc's defaults (``DYNVLA_MALLOC_TUNABLES=0``), ``--rounds`` times each, so both see the same
machine conditions. Each child reports ms per step (after compilation and warm-up), minor page
faults and kernel / user CPU seconds per step (``getrusage`` over the timed steps). Prints one JSON
object with every round and the medians (also written to ``--out``). A benchmark, not a test.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time

from dynvla_jax import hostenv


def child(args) -> dict:
  """Time the train step in this process (run by the parent with or without the tunables)."""
  import jax

  from dynvla_jax.stages import synthetic
  from dynvla_jax.train import optimizer, sharding
  from dynvla_jax.train import state as state_lib

  cfg, _, task = synthetic.sft_task(args.preset, cot=args.cot)
  tx = optimizer.make(cfg.optim, cfg.loop.steps)
  lr = optimizer.schedule(cfg.optim, cfg.loop.steps)
  mesh = sharding.make_mesh()
  state, shard = state_lib.init_train_state(task.init, tx, jax.random.key(0), mesh)
  step = state_lib.jit_train_step(state_lib.make_train_step(task.loss, tx, lr, task.post_update), shard, mesh)
  batches = [sharding.shard_batch(task.batch(s), mesh) for s in range(2)]
  key = jax.random.key(1)
  for i in range(3):  # compile and warm up
    state, m = step(state, batches[i % 2], key)
  jax.block_until_ready(m)
  r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
  for i in range(args.steps):
    state, m = step(state, batches[i % 2], key)
  jax.block_until_ready((state, m))
  dt_s, r1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF)
  n = args.steps
  return {"glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""), "loss": float(m["loss"]),
          "loss_terms": {t: float(m[t]) for t in task.loss_terms},
          "ms_per_step": 1000 * dt_s / n,
          "minor_faults_per_step": (r1.ru_minflt - r0.ru_minflt) / n,
          "sys_s_per_step": (r1.ru_stime - r0.ru_stime) / n, "user_s_per_step": (r1.ru_utime - r0.ru_utime) / n}


def run_child(argv: list[str], tuned: bool) -> dict:
  env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", hostenv.OPT_OUT)}
  if tuned:
    env["GLIBC_TUNABLES"] = hostenv.tunables_value()
  else:
    env[hostenv.OPT_OUT] = "0"
  out = subprocess.run([sys.executable, "-m", "benchmarks.host_malloc", "--child", *argv], env=env,
                       capture_output=True, text=True, check=False)
  if out.returncode != 0:
    raise RuntimeError(f"benchmarks.host_malloc child (tuned={tuned}) failed:\n{out.stderr[-4000:]}")
  return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> dict | None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--preset", default="small")
  ap.add_argument("--cot", default="dynamics", choices=("dynamics", "none"))
  ap.add_argument("--steps", type=int, default=20, help="timed steps per child")
  ap.add_argument("--rounds", type=int, default=3, help="children per setting, alternating")
  ap.add_argument("--out", default=None, help="also write the JSON here")
  ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
  args = ap.parse_args(argv)
  if args.steps < 1 or args.rounds < 1:
    ap.error(f"expected --steps >= 1 and --rounds >= 1, got {args.steps} and {args.rounds}")
  if args.child:
    print(json.dumps(child(args)))
    return None
  if not hostenv.applies({}):
    ap.error(f"the tunables need Linux with glibc; this is {sys.platform} with {platform.libc_ver()[0] or 'no glibc'}")
  child_argv = ["--preset", args.preset, "--cot", args.cot, "--steps", str(args.steps)]
  rounds = {"tuned": [], "default": []}
  for _ in range(args.rounds):
    for name in ("tuned", "default"):
      rounds[name].append(run_child(child_argv, name == "tuned"))
  med = {name: {k: statistics.median(r[k] for r in rs) for k in rs[0] if k not in ("glibc_tunables", "loss", "loss_terms")}
         for name, rs in rounds.items()}
  result = {"benchmark": "host_malloc", "preset": args.preset, "cot": args.cot, "steps": args.steps,
            "tunables": hostenv.tunables_value(), "median": med,
            "speedup": med["default"]["ms_per_step"] / med["tuned"]["ms_per_step"], "rounds": rounds,
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()}}
  print(json.dumps(result, indent=1))
  if args.out:
    with open(args.out, "w") as f:
      json.dump(result, f, indent=1)
  return result


if __name__ == "__main__":
  main()
