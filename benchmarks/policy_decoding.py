"""Decoding speed of the policy: batch-1 latency for K = 0 and K = 2, batched throughput, KV cache vs none.

    python -m benchmarks.policy_decoding --preset small [--workdirs SFT_K0_DIR SFT_K2_DIR] [--reps 20]

For each horizon K (default 0 and 2) it times, after compilation:
  * batch-1 latency of one plan (prefill + KV-cache decode + format check + FAST decode), median of
    ``--reps`` contexts;
  * batched throughput (plans / s) at ``--batch`` contexts per call;
  * the same batch-1 decode without a KV cache (the whole sequence re-run for every token), and the
    speed-up of the cache;
  * the parts of the batch-1 latency: the prefill alone, the cost of one decoded token (the slope of
    a fixed-length decode loop) and the bytes of weights each decoded token reads (at batch 1 a
    step is a chain of matrix-vector products, bound by reading those weights, not by FLOPs).
Given trained SFT workdirs (``--workdirs``, one per K, e.g. the ``--cot none`` and ``--cot dynamics``
runs) the policies are the trained ones, fed the world's test contexts, so sequence lengths are the
real ones; without them the
model is a freshly initialised one of the preset's size with constrained decoding (its action segment
then runs until the FAST symbols are used up, so lengths are those of a random policy; reported).
The K = 2 / K = 0 latency ratio is measured again in ``--rounds`` alternating rounds (each round times
every horizon's batch-1 plans back to back, after one untimed warm-up plan per horizon and round), so
both horizons see the same machine conditions: on a shared CPU whose speed drifts by tens of percent
within a minute, the two separate measurements above can be taken at different speeds. The alternating
ratio (median of all K = 2 plans over median of all K = 0 plans, with each round's own ratio) is the
headline ``latency_ratio_k2_over_k0``; the ratio of the separate measurements is kept as
``latency_ratio_sequential``. The rounds time the decoding without a cache too, so
``kv_cache_speedup_k2`` (and ``alternating.kv_cache_speedup`` per K) come from the same conditions.
Prints one JSON object (also written to ``--out``). A benchmark, not a test.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax.actions import fast, fast_jax, synthetic
from dynvla_jax.models import dynamics_tokenizer as dt
from dynvla_jax.models import policy as policy_lib
from dynvla_jax.policy import decoding, planner as planner_lib, vocab as vocab_lib
from dynvla_jax.stages import sft
from dynvla_jax.world import text


def random_planner(preset: str, horizon: int, seed: int = 0) -> planner_lib.Planner:
  cfg = sft.get_config(preset)
  tok = fast.fit(synthetic.trajectories(2048, seed=seed), cfg.fast)
  vocab = vocab_lib.Vocab.create(dt.TokenizerConfig(), tok, len(text.WORDS), horizon)
  model_cfg = dataclasses.replace(cfg.model, vocab_size=vocab.size, max_len=vocab.max_len)
  params = policy_lib.init_jit(model_cfg, jax.random.key(seed))
  return planner_lib.Planner(model_cfg, params, vocab, fast_jax.tables(tok),
                             decoding.DecodeConfig(constrained=True))


def _observations(p: planner_lib.Planner, n: int, seed: int = 0) -> planner_lib.Observation:
  rng = np.random.default_rng(seed)
  h, w = p.config.image_size
  return planner_lib.Observation(
      images=rng.integers(0, 256, (n, p.config.num_frames, h, w, 3), dtype=np.uint8),
      instruction=rng.integers(1, p.vocab.num_words, (n, p.config.text_len - 1)).astype(np.int32),
      ego_state=(rng.normal(size=(n, 5)) * [3, 0.2, 1, 0.5, 0.1] + [8, 0, 0, 0, 0]).astype(np.float32))


def _take(obs: planner_lib.Observation, idx) -> planner_lib.Observation:
  return jax.tree.map(lambda x: np.asarray(x)[idx], obs)


def _time(fn, reps: int) -> list[float]:
  fn(0)  # compile
  out = []
  for i in range(reps):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(i))
    out.append(time.perf_counter() - t0)
  return out


def _test_observations(preset: str, n: int, world_cache_dir: str) -> planner_lib.Observation:
  """The first n contexts of the world's test split (what a trained policy is evaluated on)."""
  from dynvla_jax.world import dataset
  w = sft.get_config(preset).world_config()
  return planner_lib.Observation.from_sample(dataset.WorldDataset(w, world_cache_dir or None).batch("test", 0, n))


def _breakdown(p: planner_lib.Planner, obs: planner_lib.Observation, reps: int) -> tuple[float, float]:
  """(prefill ms, ms per decoded token) at batch 1: the prefill alone, and the slope of a fixed
  number of ``Policy.step`` calls (greedy, in one compiled loop) between 4 and 20 tokens."""
  model = policy_lib.Policy(p.config)
  images, ego = jnp.asarray(obs.images), jnp.asarray(obs.ego_state)
  txt = planner_lib.text_ids(p.vocab, jnp.asarray(obs.instruction))
  prefill = jax.jit(lambda params: model.apply({"params": params}, images, txt, ego,
                                               method=policy_lib.Policy.prefill))

  def steps(n):
    @jax.jit
    def run(params):
      logits, cache = model.apply({"params": params}, images, txt, ego, method=policy_lib.Policy.prefill)

      def body(i, carry):
        logits, cache = carry
        token = jnp.argmax(logits, axis=-1).astype(jnp.int32)
        return model.apply({"params": params}, token, i, cache, jnp.zeros_like(token),
                           method=policy_lib.Policy.step)
      return jax.lax.fori_loop(0, n, body, (logits, cache))
    return run

  pre = float(np.median(_time(lambda i: prefill(p.params), reps)))
  short, long = steps(4), steps(20)
  t_short = float(np.median(_time(lambda i: short(p.params), reps)))
  t_long = float(np.median(_time(lambda i: long(p.params), reps)))
  return pre * 1e3, (t_long - t_short) / 16 * 1e3


def _weight_bytes(p: planner_lib.Planner) -> int:
  """Bytes of the matmul weights one decode step reads (every block and the head; embeddings are gathered)."""
  leaves = jax.tree_util.tree_leaves_with_path(p.params)
  keep = [x for path, x in leaves if any(getattr(k, "key", "").startswith(("block", "head")) for k in path)]
  return int(sum(x.size * x.dtype.itemsize for x in keep))


def plan_fns(p: planner_lib.Planner, obs: planner_lib.Observation) -> dict[str, Callable[[int], Any]]:
  """Batch-1 plan of context i: with the KV cache (``p.plan``) and re-running the sequence per token."""
  model = policy_lib.Policy(p.config)

  @jax.jit
  def recompute(images, instruction, ego, key):
    txt = planner_lib.text_ids(p.vocab, instruction)
    gen = decoding.generate_recompute(model, p.params, p.vocab, images, txt, ego, key, p.decode)
    return planner_lib.decode_plan(p.vocab, p.tables, gen).trajectory

  def one_recompute(i):
    o = _take(obs, [i])
    return recompute(jnp.asarray(o.images), jnp.asarray(o.instruction), jnp.asarray(o.ego_state),
                     jax.random.key(0))

  return {"cached": lambda i: p.plan(_take(obs, [i])).trajectory, "recompute": one_recompute}


def bench(p: planner_lib.Planner, reps: int, batch: int, obs: planner_lib.Observation,
          fns: dict[str, Callable[[int], Any]]) -> dict[str, float]:
  """The sequential measurements of one planner; ``fns`` = ``plan_fns(p, obs)``."""
  lat = _time(fns["cached"], reps)
  big = _take(obs, np.arange(batch))
  thr = _time(lambda i: p.plan(big).trajectory, max(3, reps // 4))
  lengths = p.plan(big).length
  rec = _time(fns["recompute"], max(3, reps // 2))
  prefill_ms, token_ms = _breakdown(p, _take(obs, [0]), reps)
  return {"latency_ms_batch1": float(np.median(lat) * 1e3),
          "throughput_plans_per_s": float(batch / np.median(thr)),
          "recompute_latency_ms_batch1": float(np.median(rec) * 1e3),
          "kv_cache_speedup": float(np.median(rec) / np.median(lat)),
          "prefill_ms_batch1": prefill_ms, "decode_ms_per_token_batch1": token_ms,
          "weight_mbytes_per_token": _weight_bytes(p) / 1e6,
          "mean_generated_tokens": float(np.mean(lengths)), "prefix_len": p.config.prefix_len,
          "max_len": p.vocab.max_len}


def alternating(fns: dict[str, Callable[[int], Any]], reps: int, rounds: int) -> dict[str, Any]:
  """Median latency (ms) of each batch-1 function over ``rounds`` rounds that run every function on
  ``reps`` contexts in turn (one untimed warm-up call each per round), and each round's medians."""
  times: dict[str, list[float]] = {k: [] for k in fns}
  per_round: list[dict[str, float]] = []
  for fn in fns.values():
    jax.block_until_ready(fn(0))  # compile
  for _ in range(rounds):
    this = {}
    for name, fn in fns.items():
      jax.block_until_ready(fn(0))  # warm-up: the caches hold this function's weights again
      t = []
      for i in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(i))
        t.append(time.perf_counter() - t0)
      times[name] += t
      this[name] = float(np.median(t) * 1e3)
    per_round.append(this)
  return {"latency_ms_batch1": {k: float(np.median(v) * 1e3) for k, v in times.items()}, "rounds": per_round}


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--preset", default="small", help="SFT preset whose model size is timed (random init)")
  ap.add_argument("--horizons", default="0,2", help="K values (random-init mode)")
  ap.add_argument("--workdirs", nargs="*", default=[], help="trained SFT workdirs instead of random init")
  ap.add_argument("--reps", type=int, default=20)
  ap.add_argument("--batch", type=int, default=64)
  ap.add_argument("--world-cache-dir", default="", help="world shard cache (test contexts for --workdirs)")
  ap.add_argument("--rounds", type=int, default=8, help="alternating rounds of the K=2 / K=0 ratio (0: skip)")
  ap.add_argument("--out", default="", help="also write the JSON here")
  args = ap.parse_args(argv)
  runs, fns = {}, {}  # fns: each horizon's batch-1 plan functions (compiled once, reused by the rounds)
  n = max(args.reps, args.batch)
  if args.workdirs:
    obs = _test_observations(args.preset, n, args.world_cache_dir)
    planners = [(f" ({wd})", sft.load(wd)[0]) for wd in args.workdirs]
  else:
    planners = [("", random_planner(args.preset, int(k))) for k in args.horizons.split(",")]
    obs = _observations(planners[0][1], n)
  for suffix, p in planners:
    k = f"K={p.vocab.horizon}"
    fns[k] = plan_fns(p, obs)
    runs[k + suffix] = bench(p, args.reps, args.batch, obs, fns[k])
  lat = {k.split(" ")[0]: v["latency_ms_batch1"] for k, v in runs.items()}
  out = {"benchmark": "policy_decoding", "preset": args.preset, "trained": bool(args.workdirs),
         "device": str(jax.devices()[0]), "machine": platform.processor() or platform.machine(),
         "runs": runs}
  if "K=0" in lat and "K=2" in lat:
    out["latency_ratio_sequential"] = lat["K=2"] / lat["K=0"]
    out["latency_ratio_k2_over_k0"] = out["latency_ratio_sequential"]
    if args.rounds > 0:
      alt = alternating({f"{k}{' recompute' if kind == 'recompute' else ''}": fns[k][kind]
                         for k in ("K=0", "K=2") for kind in ("cached", "recompute")}, args.reps, args.rounds)
      lat_alt = alt["latency_ms_batch1"]
      out["alternating"] = {**alt, "round_ratios": [r["K=2"] / r["K=0"] for r in alt["rounds"]],
                            "kv_cache_speedup": {k: lat_alt[f"{k} recompute"] / lat_alt[k] for k in ("K=0", "K=2")}}
      out["latency_ratio_k2_over_k0"] = lat_alt["K=2"] / lat_alt["K=0"]
      out["kv_cache_speedup_k2"] = out["alternating"]["kv_cache_speedup"]["K=2"]
  text_out = json.dumps(out, indent=1)
  print(text_out)
  if args.out:
    with open(args.out, "w") as f:
      f.write(text_out)
  return 0


if __name__ == "__main__":
  sys.exit(main())
