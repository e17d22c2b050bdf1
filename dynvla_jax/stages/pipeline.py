"""The whole method in one command: world -> tokenizer -> FAST -> dynamics tokens -> SFT -> RFT -> report.

``run(preset, workdir)`` runs the stages below in order, each in its own directory under ``workdir``:

    world/          preview of the test split (contact sheet, statistics); fills the shared scene cache
    tokenizer/      stage 1, the Dynamics Tokenizer (figures: reconstructions, transfer, active codes)
    fast/           the FAST action tokenizer fitted on the train trajectories (shared by every policy)
    cache/sft/      the dynamics tokens of the train and test splits from the frozen tokenizer (cached)
    sft_none/       SFT without CoT (actions only)          sft_dynamics/   SFT with Dynamics CoT
    ego_mlp/        the NAVSIM ego-status MLP baseline
    rft_none/       GRPO on sft_none                          rft_dynamics/   GRPO on sft_dynamics (DynVLA)
    evaluation/     every trained row and the baselines on the test split (table.md, figures)
    closed_loop/    Bench2Drive-style closed loop: DynVLA, the expert and constant velocity on held-out routes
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
import shutil
import subprocess
import sys
import time
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from dynvla_jax.actions import fast
from dynvla_jax.train import config as config_lib
from dynvla_jax.world import config as wconfig

PRESETS: tuple[str, ...] = ("tiny", "small", "base", "paper")
STATE_FILE = "pipeline.json"
# Override prefixes: "sft" / "rft" reach both runs of the stage, "sft_none" etc. one of them.
GROUPS: tuple[str, ...] = ("tokenizer", "sft", "sft_none", "sft_dynamics", "ego_mlp", "rft", "rft_none",
                           "rft_dynamics")
# Measured wall time of each stage on the 2-core CPU machine (seconds), for the time estimate.
EXPECTED_SECONDS: dict[str, dict[str, float]] = {
    "tiny": {"world": 10, "tokenizer": 25, "fast": 3, "tokens": 5, "sft_none": 25, "sft_dynamics": 30,
             "ego_mlp": 10, "rft_none": 25, "rft_dynamics": 30, "evaluation": 25, "closed_loop": 75,
             "report": 5},
    "small": {"world": 40, "tokenizer": 470, "fast": 15, "tokens": 60, "sft_none": 340, "sft_dynamics": 400,
              "ego_mlp": 60, "rft_none": 300, "rft_dynamics": 420, "evaluation": 60, "closed_loop": 240,
              "report": 10},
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
  from dynvla_jax.stages import sft
  out = {}
  for cot in ("none", "dynamics"):
    data = sft.prepare(sft_config(ctx, cot), ctx.path("cache", "sft"))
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
      planning={"w/o CoT": ctx.path("sft_none"), "Dynamics CoT": ctx.path("sft_dynamics")})
  return {"pdms": summary["pdms"]}


def _closed_loop(ctx: Context) -> dict[str, Any]:
  """Bench2Drive-style closed loop: DynVLA (Dynamics CoT + RFT) beside the expert and constant velocity."""
  from dynvla_jax import closed_loop
  from dynvla_jax.stages import evaluate
  s = closed_loop.run(closed_loop.get_config(ctx.preset), ctx.path("closed_loop"), policy=ctx.path("rft_dynamics"),
                      policy_name=evaluate.row_name("rft_dynamics"))
  return {name: {"driving_score": r["driving_score"], "success_rate": r["success_rate"]}
          for name, r in s["rows"].items()}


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


STAGES: tuple[Stage, ...] = (
    Stage("world", "world preview", _world, lambda c: world_config(c), outputs=("world/summary.json",)),
    Stage("tokenizer", "Dynamics Tokenizer (stage 1)", _tokenizer, tokenizer_config,
          outputs=("tokenizer/summary.json",)),
    Stage("fast", "FAST action tokenizer fit", fit_fast, lambda c: sft_config(c, "dynamics").fast,
          outputs=(f"fast/{fast.META_FILE}",)),
    Stage("tokens", "dynamics-token caching", _tokens,
          lambda c: [sft_config(c, "none").data, sft_config(c, "dynamics").data, tokenizer_config(c)]),
    Stage("sft_none", "SFT w/o CoT (stage 2)", _sft("none"), lambda c: sft_config(c, "none"),
          outputs=("sft_none/summary.json",)),
    Stage("sft_dynamics", "SFT with Dynamics CoT (stage 2)", _sft("dynamics"),
          lambda c: [sft_config(c, "dynamics"), tokenizer_config(c)], outputs=("sft_dynamics/summary.json",)),
    Stage("ego_mlp", "ego-status MLP baseline", _ego_mlp, ego_mlp_config, outputs=("ego_mlp/summary.json",)),
    Stage("rft_none", "GRPO on SFT w/o CoT (stage 3)", _rft("none"),
          lambda c: [rft_config(c, "none"), sft_config(c, "none")], outputs=("rft_none/summary.json",)),
    Stage("rft_dynamics", "GRPO on SFT with Dynamics CoT (stage 3)", _rft("dynamics"),
          lambda c: [rft_config(c, "dynamics"), sft_config(c, "dynamics"), tokenizer_config(c)],
          outputs=("rft_dynamics/summary.json",)),
    Stage("evaluation", "evaluation on the test split", _evaluation, None, outputs=("evaluation/summary.json",)),
    Stage("closed_loop", "closed-loop driving (Bench2Drive-style)", _closed_loop, None,
          outputs=("closed_loop/summary.json",)),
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


def _write_state(workdir: str, state: Mapping[str, Any]) -> None:
  path = os.path.join(workdir, STATE_FILE)
  tmp = path + ".tmp"
  with open(tmp, "w") as f:
    json.dump(state, f, indent=2)
  os.replace(tmp, path)  # atomic: an interrupted write never leaves a broken state file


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


def estimate_remaining(preset: str, todo: Sequence[str], done_now: Mapping[str, float]) -> float | None:
  """Seconds left: the expected times of ``todo`` scaled by (actual / expected) of the stages run so far."""
  table = EXPECTED_SECONDS.get(preset)
  if table is None:
    return None
  known = [s for s in done_now if s in table]
  spent = sum(done_now[s] for s in known)
  expected = sum(table[s] for s in known)
  factor = spent / expected if spent > 0 and expected > 0 else 1.0
  return factor * sum(table.get(s, 0.0) for s in todo)


# Runner ---------------------------------------------------------------------------------------------
def run(preset: str, workdir: str, *, overrides: Sequence[str] = (), stages: Sequence[str] | None = None,
        log: Callable[[str], None] | None = None, mesh: str = "") -> dict[str, Any]:
  """Run (or resume) the pipeline in ``workdir``; returns the final ``summary.json`` content.

  Args:
    preset: tiny, small, base or paper (every stage's preset of that name).
    workdir: the run directory.
    overrides: ``stage.key=value`` strings (see the module doc).
    stages: run only these (by name, in pipeline order); the default is all of them.
    log: where the progress lines go (default: stderr, through tqdm so bars are not broken).
    mesh: the training stages' device mesh (``--mesh data=4,fsdp=2``; the mesh is not part of any
      stage's config, so a run may resume on another mesh).
  """
  if preset not in PRESETS:
    raise ValueError(f"--preset: expected one of {PRESETS}, got {preset!r}")
  if stages is not None:
    unknown = sorted(set(stages) - set(STAGE_NAMES))
    if unknown:
      raise ValueError(f"--stages: unknown {unknown}; expected names from {STAGE_NAMES}")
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
  state.update(preset=preset, commit=git_commit(), overrides=list(overrides))
  state.setdefault("stages", {})
  selected = [s for s in STAGES if stages is None or s.name in stages]
  t_start = time.perf_counter()
  ran_now: dict[str, float] = {}
  order = [s.name for s in STAGES]
  for i, stage in enumerate(selected):
    rec = state["stages"].get(stage.name, {})
    # What a config-less stage depends on: every stage before it in the pipeline, whether selected
    # this time or not, as recorded (fingerprint and finish time), so that `--stages report` alone
    # still reruns the report after an earlier stage ran in another invocation.
    earlier = [(n, state["stages"].get(n, {}).get("fingerprint"), state["stages"].get(n, {}).get("finished"))
               for n in order[:order.index(stage.name)]]
    fp = _fingerprint(ctx, stage, earlier)
    head = f"[{preset} {i + 1}/{len(selected)}] {stage.name}"
    if _is_current(rec, fp, ctx, stage):
      log(f"{head}: done ({_fmt(rec.get('seconds', 0))}), skipped")
      continue
    todo = [stage.name] + [s.name for s in selected[i + 1:] if _will_rerun(ctx, s, state)]
    left = estimate_remaining(preset, todo, ran_now)
    eta = f" | about {_fmt(left)} left" if left is not None else ""
    log(f"{head}: {stage.title} | elapsed {_fmt(time.perf_counter() - t_start)}{eta}")
    state["stages"][stage.name] = {"status": "running", "fingerprint": fp, "commit": state["commit"],
                                   "started": _now()}
    _write_state(workdir, state)
    t0 = time.perf_counter()
    result = stage.run(ctx)
    seconds = time.perf_counter() - t0
    ran_now[stage.name] = seconds
    record = {"status": "done", "fingerprint": fp, "commit": state["commit"],
              "started": state["stages"][stage.name]["started"], "finished": _now(), "seconds": seconds,
              "result": result}
    if stage.config is not None and rec.get("status") == "done" and _same_json(rec.get("result"), result):
      # The same result as the finished run before (e.g. a training stage rerun after a config field was
      # added, which found its checkpoint complete and only evaluated again): that run stays the record
      # of how the result was made (commit, wall time); the rerun is noted beside it. "finished" is the
      # rerun's, so the stages after it still rerun. Config-less stages (evaluation, report) rerun
      # because their inputs changed and rewrite their outputs with the current code, and a result as
      # thin as the report's path says nothing about that, so their rerun is always the record.
      record.update(commit=rec.get("commit"), started=rec.get("started"), seconds=rec.get("seconds"),
                    rerun={"commit": state["commit"], "seconds": seconds})
      log(f"{head}: same result as its run at {str(rec.get('commit'))[:12]}, whose commit and time stay recorded")
    state["stages"][stage.name] = record
    _write_state(workdir, state)
    log(f"{head}: finished in {_fmt(seconds)}")
  total = time.perf_counter() - t_start
  log(f"[{preset}] pipeline finished in {_fmt(total)} (this invocation); report: "
      f"{os.path.join(workdir, 'report.md')}")
  path = os.path.join(workdir, "summary.json")
  return json.load(open(path)) if os.path.exists(path) else {}


def _now() -> str:
  return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
