"""GRPO rollout throughput: the group vmapped over G against a Python loop over G (G = 8 by default).

    python -m benchmarks.rft_rollouts --preset small [--sft SFT_WORKDIR] [--group 8] [--contexts 4]

Both variants do the whole rollout of ``stages.rft``: prefill, sampling until EOA (temperature 1),
format check, FAST decode and the PDM Score of every sample. ``vmap``: one compiled call with the
decode loop vmapped over the G keys and the prefix shared (``decoding.generate_group``). ``loop``: G
calls of the compiled single-sample rollout (``decoding.generate``), one per key. Scoring alone is
timed too, to show it is not the bottleneck. The policy is the given SFT run's, else a freshly
initialised one of the preset's size; scenes are the world's first test samples. Prints one JSON
object (also to ``--out``). A benchmark, not a test.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import policy_decoding
from dynvla_jax.metrics import pdm
from dynvla_jax.models import policy as policy_lib
from dynvla_jax.policy import decoding, planner as planner_lib
from dynvla_jax.stages import rft, sft
from dynvla_jax.world import dataset


def _median_time(fn, reps: int) -> float:
  jax.block_until_ready(fn())  # compile
  times = []
  for _ in range(reps):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    times.append(time.perf_counter() - t0)
  return float(np.median(times))


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--preset", default="small", help="SFT preset (model size and world) without --sft")
  ap.add_argument("--sft", default="", help="a trained SFT workdir (default: random init of the preset)")
  ap.add_argument("--group", type=int, default=8)
  ap.add_argument("--contexts", type=int, default=4, help="contexts per rollout batch (B)")
  ap.add_argument("--reps", type=int, default=5)
  ap.add_argument("--world-cache-dir", default="", help="the world's shard cache, if one exists")
  ap.add_argument("--out", default="")
  args = ap.parse_args(argv)

  if args.sft:
    planner, _ = sft.load(args.sft)
  else:
    planner = policy_decoding.random_planner(args.preset, 2)
  world = sft.get_config(args.preset).world_config()
  ds = dataset.WorldDataset(world, args.world_cache_dir or None)
  ctx = rft.Contexts.from_samples(ds.batch("test", 0, args.contexts))
  batch = jax.tree.map(jnp.asarray, ctx.batch(np.arange(args.contexts), planner.vocab))
  grpo = rft.GRPOConfig(group=args.group)
  model = policy_lib.Policy(planner.config)
  vocab, tables, params = planner.vocab, planner.tables, planner.params
  keys = jax.random.split(jax.random.key(0), args.group)

  @jax.jit
  def group_rollout(params, batch, keys):
    gen = decoding.generate_group(model, params, vocab, batch.images, batch.text, batch.ego_state, keys,
                                  grpo.decode_config())
    plan = planner_lib.decode_plan(vocab, tables, gen)
    return rft.score_rewards(plan.trajectory, plan.valid, plan.valid_format, batch, grpo)[0]

  @jax.jit
  def single_rollout(params, batch, key):
    gen = decoding.generate(model, params, vocab, batch.images, batch.text, batch.ego_state, key,
                            grpo.decode_config())
    plan = planner_lib.decode_plan(vocab, tables, gen)
    one = jax.tree.map(lambda x: x[:, None], plan)
    return rft.score_rewards(one.trajectory, one.valid, one.valid_format, batch, grpo)[0]

  @jax.jit
  def score_only(batch, traj):
    return jax.vmap(pdm.pdm_score_group_one)(traj, batch.ego_state, batch.scene, batch.reference)[0].pdms

  n = args.contexts * args.group
  t_vmap = _median_time(lambda: group_rollout(params, batch, keys), args.reps)
  t_loop = _median_time(lambda: [single_rollout(params, batch, k) for k in keys], args.reps)
  traj = jnp.broadcast_to(batch.reference[:, None], (args.contexts, args.group, 8, 3))
  t_score = _median_time(lambda: score_only(batch, traj), args.reps)
  out = {"benchmark": "rft_rollouts", "preset": args.preset, "trained_policy": bool(args.sft), "group": args.group,
         "contexts": args.contexts, "device": str(jax.devices()[0]),
         "vmap_rollouts_per_s": n / t_vmap, "loop_rollouts_per_s": n / t_loop, "speedup": t_loop / t_vmap,
         "scoring_seconds": t_score, "scoring_share_of_vmap_rollout": t_score / t_vmap}
  text = json.dumps(out, indent=1)
  print(text)
  if args.out:
    with open(args.out, "w") as f:
      f.write(text)
  return 0


if __name__ == "__main__":
  sys.exit(main())
