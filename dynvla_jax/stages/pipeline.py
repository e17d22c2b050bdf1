"""The whole method in one command: world -> tokenizer -> FAST -> dynamics tokens -> SFT -> RFT -> report.

``run(preset, workdir)`` runs the stages below, each in its own directory under ``workdir``: one after
another in this process (``jobs=1``), or up to ``jobs`` at once, each in a process of its own, a stage
starting as soon as the stages it ``needs`` have finished (``--jobs 2``, the default at ``small``):

    world/          preview of the test split (contact sheet, statistics); fills the shared scene cache
    tokenizer/      stage 1, the Dynamics Tokenizer (figures: reconstructions, transfer, active codes)
    fast/           the FAST action tokenizer fitted on the train trajectories (shared by every policy)
    cache/sft/      the dynamics tokens of the train and test splits from the frozen tokenizer (cached)
    sft_none/       SFT without CoT (actions only)          sft_dynamics/   SFT with Dynamics CoT
    ego_mlp/        the NAVSIM ego-status MLP baseline
    rft_none/       GRPO on sft_none                          rft_dynamics/   GRPO on sft_dynamics (DynVLA)
    evaluation/     every trained row and the baselines on the test split (table.md, figures)
    closed_loop/    Bench2Drive-style closed loop on held-out routes: the expert and constant velocity
                    (baselines/, a stage of their own, needing nothing trained), the no-CoT RFT (rft_none/,
                    also its own stage), DynVLA (policy/), one table
    report.md       the paper's tables for this run, with figures/ beside it; summary.json

State lives in ``workdir/pipeline.json``: a finished stage is skipped on a rerun (unless its config
overrides changed, then it runs again and resumes or refuses through its own config check), an
interrupted one resumes from its last checkpoint. The stages without a config of their own (evaluation,
closed loop, report) rerun whenever an earlier stage finished again, and the report also when an
ablation study's table changed (``--stages report`` after ``experiments.ablate``). A rerun that
reproduces a finished configured stage's result keeps the commit and wall time of the run that made it. The
progress display prints, per stage, which stage runs, the elapsed time and an estimate of what is left
(from the measured stage times of the preset, scaled by how fast this machine has been so far); each
stage shows its own progress bar.

Overrides are ``stage.key=value``: ``tokenizer.loop.steps=400``, ``sft.optim.peak_lr=2e-3`` (both SFT
runs), ``sft_dynamics.horizon=1`` (one run), ``rft.grpo.group=4``, ``ego_mlp.loop.steps=100``.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from dynvla_jax import files
from dynvla_jax.actions import fast
from dynvla_jax.train import config as config_lib
from dynvla_jax.world import config as wconfig
from dynvla_jax.world import dataset

PRESETS: tuple[str, ...] = ("tiny", "small", "base", "paper")
STATE_FILE = "pipeline.json"
# Override prefixes: "sft" / "rft" reach both runs of the stage, "sft_none" etc. one of them.
GROUPS: tuple[str, ...] = ("tokenizer", "sft", "sft_none", "sft_dynamics", "ego_mlp", "rft", "rft_none",
                           "rft_dynamics")
# Measured wall time of each stage alone on the 2-core CPU machine (seconds), for the time estimate.
EXPECTED_SECONDS: dict[str, dict[str, float]] = {
    "tiny": {"world": 10, "tokenizer": 25, "fast": 3, "tokens": 5, "sft_none": 25, "sft_dynamics": 30,
             "ego_mlp": 10, "rft_none": 25, "rft_dynamics": 30, "evaluation": 25,
             "closed_loop_baselines": 30, "closed_loop_none": 15, "closed_loop": 45, "report": 5},
    # The 8a33de9 `make run`, one stage at a time; the closed loop split as its rows took in the 86ef2cb
    # `make run` (routes built 30 s, expert 51 s, constant velocity 1 s, DynVLA 164 s, GIFs); the evaluation
    # with the CoT oracle of the two Dynamics-CoT rows (87 s beside the closed loop in the 9840773 run); the
    # no-CoT RFT's closed loop (no GIF) as it took alone on the bffbd7e run's workdir (64 s; at tiny the
    # same share of the closed loop's time).
    "small": {"world": 64, "tokenizer": 781, "fast": 53, "tokens": 75, "sft_none": 477, "sft_dynamics": 578,
              "ego_mlp": 39, "rft_none": 278, "rft_dynamics": 377, "evaluation": 55,
              "closed_loop_baselines": 92, "closed_loop_none": 64, "closed_loop": 191, "report": 10},
}


@dataclasses.dataclass(frozen=True)
class Stage:
  name: str
  title: str
  run: Callable[["Context"], dict[str, Any]]  # -> a small JSON-able summary for pipeline.json
  # What determines the stage's result (resolved configs); None: everything before it (it reruns
  # whenever an earlier stage ran).
  config: Callable[["Context"], Any] | None
  # A config-less stage's other inputs, e.g. files written outside the pipeline: a JSON-able digest of
  # them (empty when there are none), which joins its fingerprint, so it reruns when they change.
  inputs: Callable[["Context"], Any] | None = None
  # Files (relative to the workdir) that a finished run of the stage leaves: while one is missing, e.g.
  # after the stage's folder was moved aside to train it afresh, the stage is not finished.
  outputs: tuple[str, ...] = ()
  # The stages whose outputs this one reads (or a function of the context giving them, when that depends
  # on the config); None: every stage before it. The parallel runner starts a stage once these have
  # finished, and a config-less stage's fingerprint follows them (and what they need in turn).
  needs: tuple[str, ...] | Callable[["Context"], tuple[str, ...]] | None = None
  # The parallel runner starts it only when no other stage runs, and starts nothing beside it: for a stage
  # whose programs share the cores worst (the tokenizer; measured above ``STAGES``).
  exclusive: bool = False
  # Stages the parallel runner finishes before starting this one although it does not read them (the
  # schedule only: neither the fingerprints nor ``upstream`` follow them).
  after: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class Context:
  """What every stage function reads: the preset, the directories and the parsed overrides."""

  preset: str
  workdir: str
  overrides: Mapping[str, Mapping[str, str]]  # {group: {key: value}}
  mesh: str = ""  # --mesh of the training stages ("" = every device on data)

  def path(self, *parts: str) -> str:
    return os.path.join(self.workdir, *parts)

  @property
  def world_cache(self) -> str:
    return self.path("cache", "world")

  def device_mesh(self):
    from dynvla_jax.train import sharding
    return sharding.make_mesh(self.mesh or None)

  def over(self, *groups: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for g in groups:
      out.update(self.overrides.get(g, {}))
    return out


def parse_overrides(items: Sequence[str]) -> dict[str, dict[str, str]]:
  """["sft.optim.peak_lr=2e-3"] -> {"sft": {"optim.peak_lr": "2e-3"}}; an unknown stage prefix raises."""
  out: dict[str, dict[str, str]] = {}
  for item in items:
    if "=" not in item or "." not in item.split("=", 1)[0]:
      raise ValueError(f"pipeline override {item!r}: expected stage.key=value with stage one of "
                       f"{sorted(GROUPS)} (e.g. tokenizer.loop.steps=400)")
    key, value = item.split("=", 1)
    group, field = key.split(".", 1)
    if group not in GROUPS:
      raise ValueError(f"pipeline override {item!r}: unknown stage {group!r}; expected one of {sorted(GROUPS)}")
    out.setdefault(group, {})[field] = value
  return out


# Stage configs --------------------------------------------------------------------------------------
def tokenizer_config(ctx: Context):
  from dynvla_jax.stages import tokenizer
  return tokenizer.get_config(ctx.preset, **{"data.world_cache_dir": ctx.world_cache,
                                             "data.cache_dir": ctx.path("cache", "tokenizer"),
                                             **ctx.over("tokenizer")})


def sft_config(ctx: Context, cot: str):
  from dynvla_jax.stages import sft
  base = {"cot": cot, "data.world_cache_dir": ctx.world_cache, "data.fast_dir": ctx.path("fast"),
          "data.cache_dir": ctx.path("cache", "sft")}
  over = ctx.over("sft", f"sft_{cot}")
  # The tokenizer feeds the Dynamics CoT, and with ``encoder_init`` either run's initial vision.
  if cot == "dynamics" or sft.get_config(ctx.preset, **{**base, **over}).encoder_init:
    base["data.tokenizer_dir"] = ctx.path("tokenizer")
  return sft.get_config(ctx.preset, **{**base, **over})


def rft_config(ctx: Context, cot: str):
  from dynvla_jax.stages import rft
  return rft.get_config(ctx.preset, **{"data.sft_dir": ctx.path(f"sft_{cot}"),
                                       "data.world_cache_dir": ctx.world_cache,
                                       **ctx.over("rft", f"rft_{cot}")})


def ego_mlp_config(ctx: Context):
  from dynvla_jax.stages import ego_mlp
  policy = sft_config(ctx, "none")  # the MLP is scored on the policies' test scenes
  return ego_mlp.get_config(ctx.preset, **{"data.world_cache_dir": ctx.world_cache,
                                           "data.cache_dir": ctx.path("cache", "ego_mlp"),
                                           "data.num_test": policy.data.num_test, **ctx.over("ego_mlp")})


def world_config(ctx: Context) -> wconfig.WorldConfig:
  return wconfig.get_world_config(ctx.preset)


# Stage functions ------------------------------------------------------------------------------------
def _world(ctx: Context) -> dict[str, Any]:
  from dynvla_jax.world import preview
  stats = preview.main(world_config(ctx), ctx.path("world"), split="test", cache_dir=ctx.world_cache)
  return {"num_samples": stats["num_samples"]}


def _tokenizer(ctx: Context) -> dict[str, Any]:
  from dynvla_jax.stages import tokenizer
  s = tokenizer.main(tokenizer_config(ctx), ctx.path("tokenizer"), mesh=ctx.device_mesh())
  return {k: s[k] for k in ("image", "bev", "codes") if k in s}


def fit_fast(ctx: Context) -> dict[str, Any]:
  """The shared FAST tokenizer at WORKDIR/fast (fitted on the train split once, then loaded)."""
  from dynvla_jax.stages import sft
  cfg = config_lib.override(sft_config(ctx, "dynamics"), {"data.fast_dir": ""})
  w = cfg.world_config()
  own = ctx.path("fast")
  tok = fast.load(own) if os.path.exists(os.path.join(own, fast.META_FILE)) else None
  if tok is None or tok.config != cfg.fast:  # none yet, or fitted with other settings: (re)fit
    if tok is not None:
      shutil.rmtree(own)
    samples = sft.load_samples(sft.world_dataset(cfg), "train", cfg.data.num_train or w.num_train)
    tok = sft.fit_or_load_fast(cfg, ctx.workdir, np.asarray(samples.trajectory, np.float64))
  return {"fingerprint": tok.fingerprint, "config": config_lib.to_dict(cfg.fast)}


def _tokens(ctx: Context) -> dict[str, Any]:
  """The SFT data of the runs that read the frozen tokenizer (the Dynamics CoT's tokens; the no-CoT run
  builds its own data when it starts, as it needs no tokenizer)."""
  from dynvla_jax.stages import sft
  out = {}
  for cot in ("none", "dynamics"):
    cfg = sft_config(ctx, cot)
    if not cfg.data.tokenizer_dir:
      continue
    data = sft.prepare(cfg, ctx.path("cache", "sft"))
    out[cot] = {"train": len(data["train"]), "test": len(data["test"])}
  return out


def _sft(cot: str) -> Callable[[Context], dict[str, Any]]:
  def run(ctx: Context) -> dict[str, Any]:
    from dynvla_jax.stages import sft
    s = sft.main(sft_config(ctx, cot), ctx.path(f"sft_{cot}"), mesh=ctx.device_mesh())
    return {"pdms": s["overall"]["pdms"], "validity": s["validity"], "format_validity": s["format_validity"]}
  return run


def _rft(cot: str) -> Callable[[Context], dict[str, Any]]:
  def run(ctx: Context) -> dict[str, Any]:
    from dynvla_jax.stages import rft
    s = rft.main(rft_config(ctx, cot), ctx.path(f"rft_{cot}"), mesh=ctx.device_mesh())
    return {"pdms": s["overall"]["pdms"], "sft_pdms": s["sft"]["overall"]["pdms"], "validity": s["validity"]}
  return run


def _ego_mlp(ctx: Context) -> dict[str, Any]:
  from dynvla_jax.stages import ego_mlp
  s = ego_mlp.main(ego_mlp_config(ctx), ctx.path("ego_mlp"), mesh=ctx.device_mesh())
  return {"pdms": s["overall"]["pdms"]}


POLICY_RUNS: tuple[str, ...] = ("sft_none", "sft_dynamics", "rft_none", "rft_dynamics")


def _evaluation(ctx: Context) -> dict[str, Any]:
  """Rows of every trained policy (from their stage evaluations) and the baselines, on the same scenes."""
  from dynvla_jax.stages import evaluate
  policy_rows = [evaluate.row_from_summary(ctx.path(r)) for r in POLICY_RUNS]
  summary = evaluate.write_evaluation(
      policy_rows, ctx.preset, ctx.path("evaluation"),
      ego_mlp=ctx.path("ego_mlp"), world_cache_dir=ctx.world_cache,
      planning={"w/o CoT": ctx.path("sft_none"), "Dynamics CoT": ctx.path("sft_dynamics")},
      oracle=True)
  return {"pdms": summary["pdms"]}


def closed_loop_config(ctx: Context):
  from dynvla_jax import closed_loop
  return closed_loop.get_config(ctx.preset)


def _scores(summary: Mapping[str, Any]) -> dict[str, Any]:
  return {name: {"driving_score": r["driving_score"], "success_rate": r["success_rate"]}
          for name, r in summary["rows"].items()}


def _closed_loop_baselines(ctx: Context) -> dict[str, Any]:
  """The closed loop's rows that need nothing trained: the expert and constant velocity."""
  from dynvla_jax import closed_loop
  return _scores(closed_loop.run(closed_loop_config(ctx), ctx.path("closed_loop", "baselines")))


def _drive(ctx: Context, run: str, out: str, gif: bool = True) -> dict[str, Any]:
  """The trained policy of ``run`` on the closed loop's routes, its summary in ``closed_loop/<out>/``."""
  from dynvla_jax import closed_loop
  from dynvla_jax.stages import evaluate
  return closed_loop.run(closed_loop_config(ctx), ctx.path("closed_loop", out), methods=(), policy=ctx.path(run),
                         policy_name=evaluate.row_name(run), gif=gif)


def _closed_loop_none(ctx: Context) -> dict[str, Any]:
  """The no-CoT RFT policy on the closed loop's routes (no GIF), so the table can set DynVLA beside the
  same recipe without the Dynamics CoT; its own stage, so it drives while DynVLA's RFT still trains."""
  return _scores(_drive(ctx, "rft_none", "rft_none", gif=False))


def _closed_loop(ctx: Context) -> dict[str, Any]:
  """Bench2Drive-style closed loop: DynVLA (Dynamics CoT + RFT) on the same routes as the baselines and
  the no-CoT RFT, one table of the four in ``closed_loop/``."""
  from dynvla_jax import closed_loop
  policy = _drive(ctx, "rft_dynamics", "policy")
  earlier = []
  for part in ("baselines", "rft_none"):
    with open(ctx.path("closed_loop", part, "summary.json")) as f:
      earlier.append(json.load(f))
  return _scores(closed_loop.merge([*earlier, policy], ctx.path("closed_loop")))


def _report(ctx: Context) -> dict[str, Any]:
  from dynvla_jax.stages import report
  path = report.write(ctx.workdir, read_state(ctx.workdir))
  return {"report": path}


def _ablation_digests(workdir: str) -> dict[str, str]:
  """sha256 of each ablation study's table (``experiments.ablate`` writes them; the report shows them)."""
  from dynvla_jax.stages import ablate
  out = {}
  for name in ablate.STUDIES:
    path = os.path.join(workdir, ablate.ABLATIONS, f"{name}.json")
    if os.path.exists(path):
      with open(path, "rb") as f:
        out[name] = hashlib.sha256(f.read()).hexdigest()[:16]
  return out


# Why the tokenizer runs alone (the `make run` of 4298e51, 2026-12-21, 2 jobs, every stage paired): beside
# it the no-CoT SFT ran at 0.6 of its speed alone and the tokenizer at 0.53 (1.2 / 2.28 steps/s), and
# FAST, which generates the train split, took 2:41 against 0:53 alone: about 1.1x one stage's work. Two
# SFT runs side by side keep 0.62 each (1.24x), and RFT (token-by-token decoding) 0.73-0.83 beside
# another stage, so the policy stages pair with each other instead.


def _sft_none_needs(ctx: Context) -> tuple[str, ...]:
  """The no-CoT run reads the FAST ids, and the tokenizer's encoder only with ``encoder_init``."""
  return ("fast", "tokens") if sft_config(ctx, "none").data.tokenizer_dir else ("fast",)


STAGES: tuple[Stage, ...] = (
    Stage("world", "world preview", _world, lambda c: world_config(c), outputs=("world/summary.json",),
          needs=()),
    # After FAST, as the tokens stage after the tokenizer needs FAST and nothing runs beside the tokenizer.
    Stage("tokenizer", "Dynamics Tokenizer (stage 1)", _tokenizer, tokenizer_config,
          outputs=("tokenizer/summary.json",), needs=("world",), exclusive=True, after=("fast",)),
    # It generates the train split into the shared scene cache itself, and could run beside the world
    # stage, but the world generator leaves nothing to share: side by side they took 1:48 and 2:42 (the
    # 98f7026 `make run`) against 0:50 and 0:53 one after the other.
    Stage("fast", "FAST action tokenizer fit", fit_fast, lambda c: sft_config(c, "dynamics").fast,
          outputs=(f"fast/{fast.META_FILE}",), needs=("world",)),
    # Alone: it is on the critical path (the Dynamics-CoT chain waits for it), and the frozen encoder's
    # batched forward shares the cores as badly as the tokenizer's training (the 8109d3b `make run`:
    # 1:59 beside the no-CoT SFT, against 68 s alone), while the no-CoT chain has minutes to spare.
    Stage("tokens", "dynamics-token caching", _tokens,
          lambda c: [sft_config(c, "none").data, sft_config(c, "dynamics").data, tokenizer_config(c)],
          needs=("tokenizer", "fast"), exclusive=True),
    Stage("sft_none", "SFT w/o CoT (stage 2)", _sft("none"), lambda c: sft_config(c, "none"),
          outputs=("sft_none/summary.json",), needs=_sft_none_needs),
    Stage("sft_dynamics", "SFT with Dynamics CoT (stage 2)", _sft("dynamics"),
          lambda c: [sft_config(c, "dynamics"), tokenizer_config(c)], outputs=("sft_dynamics/summary.json",),
          needs=("tokens",)),
    # After FAST, which fills the scene cache's train split: at once, both would generate it.
    Stage("ego_mlp", "ego-status MLP baseline", _ego_mlp, ego_mlp_config, outputs=("ego_mlp/summary.json",),
          needs=("world",), after=("fast",)),
    Stage("rft_none", "GRPO on SFT w/o CoT (stage 3)", _rft("none"),
          lambda c: [rft_config(c, "none"), sft_config(c, "none")], outputs=("rft_none/summary.json",),
          needs=("sft_none",)),
    Stage("rft_dynamics", "GRPO on SFT with Dynamics CoT (stage 3)", _rft("dynamics"),
          lambda c: [rft_config(c, "dynamics"), sft_config(c, "dynamics"), tokenizer_config(c)],
          outputs=("rft_dynamics/summary.json",), needs=("sft_dynamics",)),
    Stage("evaluation", "evaluation on the test split", _evaluation, None, outputs=("evaluation/summary.json",),
          needs=POLICY_RUNS + ("ego_mlp",)),
    # The expert and constant velocity need nothing trained: they drive in a lane the policy stages leave
    # free (after FAST, so not beside the world stage, which shares the cores worst); the no-CoT RFT drives
    # as soon as it is trained (the no-CoT chain finishes first, so beside DynVLA's RFT), and the closed
    # loop after DynVLA's RFT drives DynVLA alone.
    Stage("closed_loop_baselines", "closed loop: expert and constant velocity", _closed_loop_baselines,
          closed_loop_config, outputs=("closed_loop/baselines/summary.json",), needs=(), after=("fast",)),
    Stage("closed_loop_none", "closed loop: the no-CoT RFT", _closed_loop_none, closed_loop_config,
          outputs=("closed_loop/rft_none/summary.json",), needs=("rft_none",)),
    Stage("closed_loop", "closed-loop driving (Bench2Drive-style)", _closed_loop, None,
          outputs=("closed_loop/summary.json",), needs=("rft_dynamics", "closed_loop_baselines", "closed_loop_none")),
    Stage("report", "report", _report, None, inputs=lambda c: _ablation_digests(c.workdir),
          outputs=("report.md",)),
)
STAGE_NAMES: tuple[str, ...] = tuple(s.name for s in STAGES)


# State ----------------------------------------------------------------------------------------------
def read_state(workdir: str) -> dict[str, Any]:
  path = os.path.join(workdir, STATE_FILE)
  if not os.path.exists(path):
    return {"stages": {}}
  with open(path) as f:
    try:
      return json.load(f)
    except json.JSONDecodeError as e:
      raise ValueError(f"{path} is not valid JSON ({e}); delete it to rerun every stage (finished stages "
                       "resume from their own checkpoints)") from e


def check_world_version(workdir: str, state: Mapping[str, Any] | None = None) -> None:
  """Refuse a workdir whose stages ran on another version of the world (``dataset.WORLD_VERSION``): its
  runs, tables and caches describe scenes the code no longer makes. A state without a version predates
  its recording (c312141; the world became version 2 at 6f0e7f1, the commit before): version 1."""
  state = read_state(workdir) if state is None else state
  made = state.get("world_version", 1)
  if state.get("stages") and made != dataset.WORLD_VERSION:
    raise ValueError(f"{workdir}: its stages ran on world version {made}, this code's world is version "
                     f"{dataset.WORLD_VERSION} (see WORLD_VERSION in dynvla_jax/world/dataset.py); move the "
                     "workdir aside or use another --workdir to run the pipeline afresh")


def _write_state(workdir: str, state: Mapping[str, Any]) -> None:
  # Atomic: an interrupted write never leaves a broken state file.
  files.atomic_write_text(os.path.join(workdir, STATE_FILE), json.dumps(state, indent=2))


def git_commit() -> str:
  """The checkout's commit (with ``-dirty`` when it has uncommitted changes), or "unknown"."""
  root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  try:
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                          check=True, timeout=10).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                           capture_output=True, text=True, check=True, timeout=10).stdout.strip()
    return head + ("-dirty" if dirty else "")
  except (OSError, subprocess.SubprocessError):
    return "unknown"


def _fingerprint(ctx: Context, stage: Stage, earlier: Sequence[Any]) -> str:
  """Hash of what determines ``stage``: its resolved configs, or (``config`` None) the earlier stages'
  fingerprints and finish times (so it reruns after any of them ran)."""
  if stage.config is None:
    what: Any = list(earlier)
    extra = stage.inputs(ctx) if stage.inputs is not None else None
    if extra:  # left out when empty, so a workdir without such inputs keeps its fingerprints
      what.append(extra)
  else:
    cfg = stage.config(ctx)
    what = [config_lib.to_dict(c) if dataclasses.is_dataclass(c) else c
            for c in (cfg if isinstance(cfg, list) else [cfg])]
  return hashlib.sha256(json.dumps([ctx.preset, what], sort_keys=True, default=str).encode()).hexdigest()[:16]


def _same_json(a: Any, b: Any) -> bool:
  """Whether two stage results are equal as pipeline.json stores them (tuples become lists)."""
  dump = lambda x: json.dumps(x, sort_keys=True, default=str)  # noqa: E731
  return dump(a) == dump(json.loads(dump(b)))


def _fmt(seconds: float) -> str:
  seconds = max(0, int(round(seconds)))
  return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}" if seconds >= 3600 else \
      f"{seconds // 60}:{seconds % 60:02d}"


def _is_current(rec: Mapping[str, Any], fingerprint: str, ctx: Context, stage: Stage) -> bool:
  """Whether a stage's record says it finished with these inputs and its outputs are still there (so
  the runner skips it)."""
  return (rec.get("status") == "done" and rec.get("fingerprint") == fingerprint
          and all(os.path.exists(ctx.path(p)) for p in stage.outputs))


def _will_rerun(ctx: Context, stage: Stage, state: Mapping[str, Any]) -> bool:
  """Whether a later ``stage`` will run once the current one has (for the time estimate): it has no
  config (it reruns after any earlier stage ran, and one runs now), or it is not recorded as finished
  with its current config (e.g. the SFT stages after a preset change, and the RFT stages on them) or
  its outputs are gone."""
  return stage.config is None or not _is_current(state["stages"].get(stage.name, {}),
                                                 _fingerprint(ctx, stage, ()), ctx, stage)


# Measured on the 2-core CPU machine: two stages side by side each run at 0.62 of their speed alone
# (100 steps of the small no-CoT SFT: 2.05 + 2.04 steps/s against 3.31 alone), i.e. 1.24x the
# throughput of one; k > 2 stages share that throughput. For the time estimate only.
PARALLEL_THROUGHPUT = 1.24


def stage_rate(k: int) -> float:
  """The speed of each of ``k`` concurrent stages relative to one stage alone (the estimate's model)."""
  return 1.0 if k <= 1 else PARALLEL_THROUGHPUT / k


def simulate(seconds: Mapping[str, float], needs: Mapping[str, Sequence[str]], jobs: int,
             priority: Mapping[str, float] | None = None, exclusive: Sequence[str] = (),
             running: Sequence[str] = ()) -> float:
  """Wall seconds to run stages of these (solo) durations with at most ``jobs`` at once, each starting
  when its ``needs`` among them finished, the ready ones by descending ``priority``, at ``stage_rate``,
  an ``exclusive`` one with nothing beside it, as the parallel runner does; ``running``: already started."""
  left = {n: max(float(t), 0.0) for n, t in seconds.items()}
  prio = priority or {}
  done: set[str] = set()
  running = [n for n in running if n in left]
  clock = 0.0
  while left:
    ready = [n for n in left if n not in running and all(d in done or d not in left for d in needs.get(n, ()))]
    ready.sort(key=lambda n: -prio.get(n, 0.0))
    for n in ready:
      if len(running) >= jobs or any(r in exclusive for r in running) or (n in exclusive and running):
        break
      running.append(n)
    if not running:  # unsatisfiable needs (a cycle): count the rest as sequential
      return clock + sum(left.values())
    rate = stage_rate(len(running))
    dt = min(left[n] for n in running) / rate
    clock += dt
    for n in list(running):
      left[n] -= dt * rate
      if left[n] <= 1e-9:
        running.remove(n)
        done.add(n)
        del left[n]
  return clock


def estimate_remaining(preset: str, todo: Sequence[str], done_now: Mapping[str, float], *,
                       needs: Mapping[str, Sequence[str]] | None = None, jobs: int = 1,
                       started: Mapping[str, float] | None = None) -> float | None:
  """Seconds left: the expected times of ``todo`` scaled by (actual / expected) of the stages run so far.

  ``done_now``: solo-equivalent seconds of the stages finished in this invocation (wall seconds times
  ``stage_rate`` of the concurrency they ran at). With ``jobs`` > 1 the stages are scheduled as the
  parallel runner does (``needs``), and ``started`` gives the solo-equivalent seconds the running ones
  have already had.
  """
  table = EXPECTED_SECONDS.get(preset)
  if table is None:
    return None
  known = [s for s in done_now if s in table]
  spent = sum(done_now[s] for s in known)
  expected = sum(table[s] for s in known)
  factor = spent / expected if spent > 0 and expected > 0 else 1.0
  started = started or {}
  # A running stage has at least a few seconds left, however far past its expected time it is.
  seconds = {s: max(factor * table.get(s, 0.0) - started.get(s, 0.0), 5.0 if s in started else 0.0)
             for s in todo}
  if jobs <= 1 or needs is None:
    return sum(seconds.values())
  return simulate(seconds, needs, jobs, critical_paths(table, needs),
                  exclusive=[s.name for s in STAGES if s.exclusive], running=list(started))


def critical_paths(seconds: Mapping[str, float], needs: Mapping[str, Sequence[str]]) -> dict[str, float]:
  """Per stage, its expected seconds plus the longest chain of stages after it (the runner starts the
  ready stage with the longest first)."""
  after: dict[str, list[str]] = {n: [] for n in needs}
  for n, ds in needs.items():
    for d in ds:
      after.setdefault(d, []).append(n)
  memo: dict[str, float] = {}

  def cp(n: str, seen: frozenset = frozenset()) -> float:
    if n not in memo:
      memo[n] = seconds.get(n, 1.0) + max((cp(m, seen | {n}) for m in after.get(n, ()) if m not in seen),
                                          default=0.0)
    return memo[n]

  return {n: cp(n) for n in needs}


# Runner ---------------------------------------------------------------------------------------------
def stage_needs(ctx: Context, stage: Stage) -> tuple[str, ...]:
  """The stages ``stage`` reads (``Stage.needs``; None: every stage before it in the pipeline)."""
  order = [s.name for s in STAGES]
  if stage.needs is None:
    return tuple(order[:order.index(stage.name)]) if stage.name in order else ()
  return tuple(stage.needs(ctx) if callable(stage.needs) else stage.needs)


def upstream(ctx: Context, name: str) -> list[str]:
  """Every stage ``name`` depends on, directly or through others, in pipeline order."""
  by_name = {s.name: s for s in STAGES}
  seen: set[str] = set()
  todo = list(stage_needs(ctx, by_name[name])) if name in by_name else []
  while todo:
    n = todo.pop()
    if n in by_name and n not in seen:
      seen.add(n)
      todo += stage_needs(ctx, by_name[n])
  return [s.name for s in STAGES if s.name in seen]


def _earlier(ctx: Context, stage: Stage, state: Mapping[str, Any]) -> list[Any]:
  """What a config-less stage depends on: the stages upstream of it, whether selected this time or not,
  as recorded (fingerprint and finish time), so that `--stages report` alone still reruns the report
  after an earlier stage ran in another invocation."""
  return [(n, state["stages"].get(n, {}).get("fingerprint"), state["stages"].get(n, {}).get("finished"))
          for n in upstream(ctx, stage.name)]


def _finished_record(rec: Mapping[str, Any], stage: Stage, fp: str, commit: str, started: str, seconds: float,
                     result: Any, head: str, log: Callable[[str], None]) -> dict[str, Any]:
  """The pipeline.json record of a stage that just finished (``rec``: its record before this run)."""
  record = {"status": "done", "fingerprint": fp, "commit": commit, "started": started, "finished": _now(),
            "seconds": seconds, "result": result}
  if stage.config is not None and rec.get("status") == "done" and _same_json(rec.get("result"), result):
    # The same result as the finished run before (e.g. a training stage rerun after a config field was
    # added, which found its checkpoint complete and only evaluated again): that run stays the record
    # of how the result was made (commit, wall time); the rerun is noted beside it. "finished" is the
    # rerun's, so the stages after it still rerun. Config-less stages (evaluation, report) rerun
    # because their inputs changed and rewrite their outputs with the current code, and a result as
    # thin as the report's path says nothing about that, so their rerun is always the record.
    record.update(commit=rec.get("commit"), started=rec.get("started"), seconds=rec.get("seconds"),
                  rerun={"commit": commit, "seconds": seconds})
    log(f"{head}: same result as its run at {str(rec.get('commit'))[:12]}, whose commit and time stay recorded")
  return record


def default_jobs(preset: str) -> int:
  """Stages run at once by default: 2 at ``small``, the CPU preset (XLA's CPU programs leave part of the
  second core idle, so two stages side by side get 1.24x the throughput of one); 1 at ``tiny``, whose
  stages are mostly compilation, which two processes cannot share (its pipeline took 6:10 with 2 jobs
  against 3:58 with 1), and at the accelerator presets, where one stage has the whole device."""
  return 2 if preset == "small" else 1


COMPILATION_CACHE = os.path.join("cache", "jax")


def use_compilation_cache(workdir: str) -> str | None:
  """Share JAX's persistent compilation cache (``workdir/cache/jax``) between the stages, in this
  process and the stage processes it starts; -> its directory, or None where the environment already
  names one (``JAX_COMPILATION_CACHE_DIR``: the user's, or the test session's), which is then kept.

  Several stages compile the same programs: the world generator (world preview, FAST's train split,
  the tokenizer's val split: 21 s each at `small`, 28.5 s cold against 7.1 s from the cache), the
  policies' decoding and the PDM scorer (each SFT run's and its RFT's evaluation). A hit returns the
  executable a miss would build, so no result changes. Only programs that take at least a second to
  compile are kept; a size limit turns on JAX's file lock, so two stages never read an entry still
  being written.
  """
  if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    return None
  import jax

  directory = os.path.join(workdir, COMPILATION_CACHE)
  settings = {"jax_compilation_cache_dir": directory, "jax_persistent_cache_min_compile_time_secs": 1.0,
              "jax_compilation_cache_max_size": 8 << 30}
  for key, value in settings.items():
    os.environ[key.upper()] = str(value)  # the stage processes (--jobs 2) read it when JAX starts
    jax.config.update(key, value)  # this process (--jobs 1): JAX read its environment at import
  return directory


def run(preset: str, workdir: str, *, overrides: Sequence[str] = (), stages: Sequence[str] | None = None,
        log: Callable[[str], None] | None = None, mesh: str = "", jobs: int = 1) -> dict[str, Any]:
  """Run (or resume) the pipeline in ``workdir``; returns the final ``summary.json`` content.

  Args:
    preset: tiny, small, base or paper (every stage's preset of that name).
    workdir: the run directory.
    overrides: ``stage.key=value`` strings (see the module doc).
    stages: run only these (by name, in pipeline order); the default is all of them.
    log: where the progress lines go (default: stderr, through tqdm so bars are not broken).
    mesh: the training stages' device mesh (``--mesh data=4,fsdp=2``; the mesh is not part of any
      stage's config, so a run may resume on another mesh).
    jobs: 1 runs the stages one after another in this process; more runs up to that many at once, each
      in a process of its own (``python -m dynvla_jax.stages.pipeline_stage``) whose output goes to
      ``workdir/logs/<stage>.log``, a stage starting as soon as the stages it ``needs`` have finished.
  """
  if preset not in PRESETS:
    raise ValueError(f"--preset: expected one of {PRESETS}, got {preset!r}")
  if stages is not None:
    unknown = sorted(set(stages) - set(STAGE_NAMES))
    if unknown:
      raise ValueError(f"--stages: unknown {unknown}; expected names from {STAGE_NAMES}")
  if not isinstance(jobs, int) or jobs < 1:
    raise ValueError(f"--jobs: expected a whole number >= 1, got {jobs!r}")
  if log is None:
    from tqdm import tqdm

    def log(line: str) -> None:
      tqdm.write(line, file=sys.stderr)

  if mesh:
    from dynvla_jax.train import sharding
    sharding.parse_mesh_spec(mesh)  # a malformed spec fails before any stage runs
  workdir = os.path.abspath(workdir)  # stage configs record absolute paths: they resume from any cwd
  ctx = Context(preset=preset, workdir=workdir, overrides=parse_overrides(overrides), mesh=mesh)
  os.makedirs(workdir, exist_ok=True)
  state = read_state(workdir)
  if state.get("preset", preset) != preset:
    raise ValueError(f"{workdir}: a pipeline of preset {state['preset']!r} lives here, expected {preset!r}; "
                     "use another --workdir")
  check_world_version(workdir, state)
  state.update(preset=preset, world_version=dataset.WORLD_VERSION, commit=git_commit(), overrides=list(overrides))
  state.setdefault("stages", {})
  selected = [s for s in STAGES if stages is None or s.name in stages]
  use_compilation_cache(workdir)
  t_start = time.perf_counter()
  if jobs > 1:
    _run_parallel(ctx, selected, state, jobs, log, list(overrides))
  else:
    _run_sequential(ctx, selected, state, log)
  total = time.perf_counter() - t_start
  log(f"[{preset}] pipeline finished in {_fmt(total)} (this invocation); report: "
      f"{os.path.join(workdir, 'report.md')}")
  path = os.path.join(workdir, "summary.json")
  return json.load(open(path)) if os.path.exists(path) else {}


def _run_sequential(ctx: Context, selected: Sequence[Stage], state: dict[str, Any],
                    log: Callable[[str], None]) -> None:
  t_start = time.perf_counter()
  ran_now: dict[str, float] = {}
  for i, stage in enumerate(selected):
    rec = state["stages"].get(stage.name, {})
    fp = _fingerprint(ctx, stage, _earlier(ctx, stage, state))
    head = f"[{ctx.preset} {i + 1}/{len(selected)}] {stage.name}"
    if _is_current(rec, fp, ctx, stage):
      log(f"{head}: done ({_fmt(rec.get('seconds', 0))}), skipped")
      continue
    todo = [stage.name] + [s.name for s in selected[i + 1:] if _will_rerun(ctx, s, state)]
    left = estimate_remaining(ctx.preset, todo, ran_now)
    eta = f" | about {_fmt(left)} left" if left is not None else ""
    log(f"{head}: {stage.title} | elapsed {_fmt(time.perf_counter() - t_start)}{eta}")
    started = _now()
    state["stages"][stage.name] = {"status": "running", "fingerprint": fp, "commit": state["commit"],
                                   "started": started}
    _write_state(ctx.workdir, state)
    t0 = time.perf_counter()
    result = stage.run(ctx)
    seconds = time.perf_counter() - t0
    ran_now[stage.name] = seconds
    state["stages"][stage.name] = _finished_record(rec, stage, fp, state["commit"], started, seconds, result,
                                                   head, log)
    _write_state(ctx.workdir, state)
    log(f"{head}: finished in {_fmt(seconds)}")


# The parallel runner ----------------------------------------------------------------------------------
LOG_DIR = "logs"
POLL_SECONDS = 0.5  # how often the parallel runner looks at its stage processes
# A tqdm bar as a stage's process writes it: "desc:  42%|####      | 420/1000 [...".
_BAR = re.compile(r"(?:(?P<desc>[^\r\n|]*?):\s*)?\d+%\|[^|]*\|\s*(?P<n>\d+)/(?P<total>\d+)\b")


def stage_command(ctx: Context, stage: str, result: str, overrides: Sequence[str]) -> list[str]:
  """The command that runs one stage in a process of its own and writes its result to ``result``."""
  cmd = [sys.executable, "-m", "dynvla_jax.stages.pipeline_stage", "--preset", ctx.preset, "--workdir",
         ctx.workdir, "--stage", stage, "--result", result]
  if ctx.mesh:
    cmd += ["--mesh", ctx.mesh]
  return cmd + ["--", *overrides]


def _read_end(path: str, size: int) -> str | None:
  """The last ``size`` bytes of a file as text, or None when it cannot be read (not written yet)."""
  try:
    with open(path, "rb") as f:
      f.seek(0, os.SEEK_END)
      f.seek(max(f.tell() - size, 0))
      return f.read().decode("utf-8", "replace")
  except OSError:
    return None


def read_progress(log_path: str, tail: int = 4096) -> tuple[str, int, int] | None:
  """(description, n, total) of the last progress bar in a stage's log, or None before the first."""
  for piece in reversed(re.split(r"[\r\n]", _read_end(log_path, tail) or "")):
    m = _BAR.search(piece)
    if m:
      return (m.group("desc") or "").strip(), int(m.group("n")), int(m.group("total"))
  return None


def _progress_label(stage: str, desc: str) -> str:
  """A running stage's name with its progress bar's description (the training bar is named after the
  run, i.e. the stage: then the name alone)."""
  return stage if desc in ("", stage) else f"{stage} {desc}"


def log_tail(path: str, lines: int = 20) -> str:
  """The last lines of a log (progress-bar redraws dropped)."""
  kept = [ln.split("\r")[-1] for ln in (_read_end(path, 64 * 1024) or "").split("\n")]
  return "\n".join([ln for ln in kept if ln.strip()][-lines:])


@dataclasses.dataclass
class _Child:
  stage: Stage
  proc: subprocess.Popen
  fingerprint: str
  previous: dict[str, Any]  # its pipeline.json record before this run
  started: str
  t0: float
  log_path: str
  result_path: str
  lane: int = 0  # its progress bar's line
  solo: float = 0.0  # solo-equivalent seconds so far (for the estimate)
  bar: Any = None


def _run_parallel(ctx: Context, selected: Sequence[Stage], state: dict[str, Any], jobs: int,
                  log: Callable[[str], None], overrides: Sequence[str]) -> None:
  """Run the ready stages ``jobs`` at a time, each in its own process; this process owns pipeline.json."""
  by_name = {s.name: s for s in selected}
  needs = {s.name: [d for d in (*stage_needs(ctx, s), *s.after) if d in by_name] for s in selected}
  table = EXPECTED_SECONDS.get(ctx.preset, {})
  priority = critical_paths(table, needs)
  waiting = [s.name for s in selected]
  finished: set[str] = set()
  running: dict[str, _Child] = {}
  failed: list[tuple[str, int, str]] = []
  solo_done: dict[str, float] = {}
  os.makedirs(ctx.path(LOG_DIR), exist_ok=True)
  t_start, last_tick, last_line = time.perf_counter(), time.perf_counter(), time.perf_counter()
  show_bars = sys.stderr.isatty()
  position = {s.name: i + 1 for i, s in enumerate(selected)}
  env = dict(os.environ)
  # One process's default would take most of an accelerator's memory and leave none for the other.
  env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

  def head(name: str) -> str:
    return f"[{ctx.preset} {position[name]}/{len(selected)}] {name}"

  def eta() -> str:
    todo = [n for n in waiting if _will_rerun(ctx, by_name[n], state)] + list(running)
    left = estimate_remaining(ctx.preset, todo, solo_done, needs=needs, jobs=jobs,
                              started={n: c.solo for n, c in running.items()})
    return f" | about {_fmt(left)} left" if left is not None else ""

  def launch(stage: Stage, fp: str) -> None:
    log_path = ctx.path(LOG_DIR, f"{stage.name}.log")
    result_path = ctx.path(LOG_DIR, f"{stage.name}.result.json")
    if os.path.exists(result_path):
      os.remove(result_path)
    started = _now()
    previous = state["stages"].get(stage.name, {})
    state["stages"][stage.name] = {"status": "running", "fingerprint": fp, "commit": state["commit"],
                                   "started": started, "log": os.path.relpath(log_path, ctx.workdir)}
    _write_state(ctx.workdir, state)
    with open(log_path, "ab") as f:
      f.write(f"\n=== {stage.name} started {started} (commit {state['commit']}) ===\n".encode())
      proc = subprocess.Popen(stage_command(ctx, stage.name, result_path, overrides), stdout=f,
                              stderr=subprocess.STDOUT, env=env, stdin=subprocess.DEVNULL)
    lane = min(set(range(jobs)) - {c.lane for c in running.values()})
    child = _Child(stage, proc, fp, previous, started, time.perf_counter(), log_path, result_path, lane)
    if show_bars:
      from tqdm import tqdm
      child.bar = tqdm(total=1, desc=stage.name, position=lane, leave=False, dynamic_ncols=True,
                       file=sys.stderr)
    running[stage.name] = child
    shown = os.path.relpath(log_path)
    log(f"{head(stage.name)}: {stage.title} | elapsed {_fmt(time.perf_counter() - t_start)}{eta()} | "
        f"log {log_path if shown.startswith('..') else shown}")

  def start_ready() -> None:
    progressed = True
    while progressed and not failed:
      progressed = False
      ready = [n for n in waiting if all(d in finished for d in needs[n])]
      for name in sorted(ready, key=lambda n: -priority.get(n, 0.0)):
        stage = by_name[name]
        rec = state["stages"].get(name, {})
        fp = _fingerprint(ctx, stage, _earlier(ctx, stage, state))
        if _is_current(rec, fp, ctx, stage):
          log(f"{head(name)}: done ({_fmt(rec.get('seconds', 0))}), skipped")
          waiting.remove(name)
          finished.add(name)
          progressed = True  # what needs it may be ready now
          continue
        if len(running) >= jobs or any(c.stage.exclusive for c in running.values()):
          break
        if stage.exclusive and running:
          break  # it starts once the running stages end, and nothing of lower priority starts before it
        waiting.remove(name)
        launch(stage, fp)

  def reap(child: _Child, rc: int) -> None:
    name = child.stage.name
    seconds = time.perf_counter() - child.t0
    if child.bar is not None:
      child.bar.close()
    del running[name]
    result = None
    if rc == 0 and os.path.exists(child.result_path):
      with open(child.result_path) as f:
        result = json.load(f)
    if result is None:
      state["stages"][name] = {**state["stages"][name], "status": "failed", "exit_code": rc}
      _write_state(ctx.workdir, state)
      failed.append((name, rc, child.log_path))
      log(f"{head(name)}: failed (exit code {rc}) after {_fmt(seconds)}; its log: {child.log_path}")
      return
    state["stages"][name] = {**_finished_record(child.previous, child.stage, child.fingerprint, state["commit"],
                                                child.started, seconds, result, head(name), log),
                             "log": os.path.relpath(child.log_path, ctx.workdir)}
    _write_state(ctx.workdir, state)
    finished.add(name)
    solo_done[name] = child.solo
    log(f"{head(name)}: finished in {_fmt(seconds)}")

  try:
    start_ready()
    while running:
      time.sleep(POLL_SECONDS)
      now = time.perf_counter()
      rate = stage_rate(len(running))
      for child in list(running.values()):
        child.solo += (now - last_tick) * rate
        rc = child.proc.poll()
        if rc is not None:
          reap(child, rc)
        elif child.bar is not None:
          progress = read_progress(child.log_path)
          if progress is not None:
            desc, n, total = progress
            if child.bar.total != total:
              child.bar.reset(total=total)
            child.bar.set_description(_progress_label(child.stage.name, desc), refresh=False)
            child.bar.n = n
            child.bar.refresh()
      last_tick = now
      start_ready()
      if not show_bars and running and now - last_line >= 60:
        parts = []
        for name, child in running.items():
          progress = read_progress(child.log_path)
          what = _progress_label(name, progress[0]) + f" {progress[1]}/{progress[2]}" if progress else name
          parts.append(f"{what} ({_fmt(now - child.t0)})")
        log(f"[{ctx.preset}] running: {', '.join(parts)} | elapsed {_fmt(now - t_start)}{eta()}")
        last_line = now
  except BaseException:
    # Interrupted (Ctrl-C reaches the stages too) or broken: let every stage stop, so its last
    # checkpoint is whole; the next run resumes from there.
    for child in running.values():
      if child.proc.poll() is None:
        child.proc.send_signal(signal.SIGINT)
    deadline = time.perf_counter() + 60
    for child in running.values():
      try:
        child.proc.wait(timeout=max(deadline - time.perf_counter(), 1))
      except subprocess.TimeoutExpired:
        child.proc.kill()
      if child.bar is not None:
        child.bar.close()
    raise
  if failed:
    name, rc, path = failed[0]
    raise RuntimeError(f"pipeline stage {name} failed (exit code {rc}); the end of its log {path}:\n"
                       f"{log_tail(path)}")
  if waiting:  # only a failure stops the runner early, and that raised above
    raise RuntimeError(f"pipeline: stages {waiting} could not start; their needs {[needs[n] for n in waiting]}")


def _now() -> str:
  return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
