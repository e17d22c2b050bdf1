"""The paper's ablation studies on the built-in world: each trains what it needs, evaluates, writes its table.

``run(study, preset, workdir)`` for a pipeline workdir (``experiments.pipeline``; the studies reuse its
tokenizer, FAST tokenizer, scene cache and SFT runs, and train whatever is missing):

* ``horizon``: K = 0 .. 4 dynamics steps in the CoT, with PDMS and batch-1 latency (the paper's
  prediction-horizon table; K = 0 is SFT without CoT).
* ``tokens``: (N_ego, N_env) in (4, 4), (2, 6), (6, 2), (2, 2), (8, 8): a tokenizer per layout, then
  Dynamics-CoT SFT on its tokens.
* ``tokenizer``: decoupling off, image branch off, BEV branch off, the full tokenizer; each followed
  by Dynamics-CoT SFT.
* ``cot``: no CoT, the meta-action text CoT, Dynamics CoT and the dense visual stand-in (the future BEV
  as 8 x 8 class tokens), with latency (the paper's CoT-design and latency table).
* ``seeds``: the training-stage table (SFT with / without Dynamics CoT, each with / without RFT, and
  the ego-status MLP) over several policy-training seeds (``loop.seed`` of SFT, RFT and the MLP; the
  tokenizer and FAST stay the pipeline's), as mean +- sd with every seed's PDMS, and in how many seeds
  each of the paper's orderings holds. Seed 0 is the pipeline's own runs. At `small` one run's learned
  rows move by up to ~3 PDMS with the floating-point rounding of the machine, more than the gaps the
  paper's orderings are about, so this is the study that can say whether they hold here.

Runs are named by what they change and shared between studies (the full tokenizer of ``tokenizer`` is
the pipeline's ``tokenizer/``; K = 2 of ``horizon`` is its ``sft_dynamics/``). A finished run whose
saved config equals the requested one is read, not retrained. Tables go to
``WORKDIR/ablations/<study>.md`` and ``.json``. Every SFT run reports the test split's PDMS (the
paper ablates on SFT models; RFT is the pipeline's).
"""

from __future__ import annotations

import dataclasses
import json
import os
import statistics
from typing import Any, Callable, Mapping, Sequence

from dynvla_jax.metrics import table
from dynvla_jax.stages import pipeline
from dynvla_jax.train import config as config_lib

STUDIES: tuple[str, ...] = ("horizon", "tokens", "tokenizer", "cot", "seeds")
# The seeds study: the training-stage rows, in the order of the paper's table, then the MLP baseline.
SEED_METHODS: tuple[str, ...] = ("sft_none", "sft_dynamics", "rft_none", "rft_dynamics", "ego_mlp")
DEFAULT_SEEDS: tuple[int, ...] = (0, 1, 2)
ABLATIONS = "ablations"


@dataclasses.dataclass(frozen=True)
class Run:
  """One row: an SFT run (and the tokenizer variant it reads, if not the pipeline's)."""

  name: str  # directory name under ablations/sft (or the pipeline's own run)
  label: dict[str, Any]  # the row's key columns, e.g. {"K": 2}
  cot: str = "dynamics"
  sft: Mapping[str, Any] = dataclasses.field(default_factory=dict)  # SFT config overrides
  tokenizer: str = ""  # tokenizer variant name ("" = the pipeline's)
  tokenizer_overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)


def runs(study: str) -> list[Run]:
  """The rows of ``study``, in the paper's order."""
  if study == "horizon":
    return [Run("sft_none", {"K": 0}, cot="none")] + [
        Run("sft_dynamics" if k == 2 else f"sft_dynamics_k{k}", {"K": k}, sft={"horizon": k}) for k in (1, 2, 3, 4)]
  if study == "tokens":
    out = []
    for e, v in ((4, 4), (2, 6), (6, 2), (2, 2), (8, 8)):
      default = (e, v) == (4, 4)
      out.append(Run("sft_dynamics" if default else f"sft_tokens_{e}_{v}", {"N_ego": e, "N_env": v},
                     tokenizer="" if default else f"tokens_{e}_{v}",
                     tokenizer_overrides={} if default else {"model.n_ego": e, "model.n_env": v}))
    return out
  if study == "tokenizer":
    variants = (("no_decouple", {"Decouple": "-", "Image": "yes", "BEV": "yes"}, {"model.decouple": False}),
                ("no_image", {"Decouple": "yes", "Image": "-", "BEV": "yes"}, {"model.image_branch": False}),
                ("no_bev", {"Decouple": "yes", "Image": "yes", "BEV": "-"}, {"model.bev_branch": False}))
    return [Run(f"sft_tok_{n}", label, tokenizer=n, tokenizer_overrides=o) for n, label, o in variants] + [
        Run("sft_dynamics", {"Decouple": "yes", "Image": "yes", "BEV": "yes"})]
  if study == "cot":
    return [Run("sft_none", {"CoT": "none"}, cot="none"), Run("sft_meta", {"CoT": "textual (meta-action)"}, cot="meta"),
            Run("sft_bev", {"CoT": "visual (future BEV grid)"}, cot="bev"),
            Run("sft_dynamics", {"CoT": "Dynamics CoT"})]
  if study == "seeds":
    raise ValueError("the seeds study trains whole training-stage tables, not single SFT rows: see seed_runs()")
  raise ValueError(f"--study: expected one of {STUDIES}, got {study!r}")


def _place(ctx: pipeline.Context, shared: str, own: str, config: Any) -> str:
  """Where a run lives: the pipeline's own directory ``shared`` when it holds this very config (or is empty
  and no overrides are in play), else ``own`` under ablations/ (so a study never alters the pipeline's runs)."""
  if _finished(shared, config) is not None:
    return shared
  if not os.path.exists(os.path.join(shared, "config.json")) and not ctx.overrides:
    return shared
  return own


def tokenizer_dir(ctx: pipeline.Context, r: Run) -> tuple[str, Any]:
  cfg = config_lib.override(pipeline.tokenizer_config(ctx), dict(r.tokenizer_overrides))
  own = ctx.path(ABLATIONS, "tokenizer", r.tokenizer or "default")
  return (own if r.tokenizer else _place(ctx, ctx.path("tokenizer"), own, cfg)), cfg


def sft_dir(ctx: pipeline.Context, r: Run) -> tuple[str, Any]:
  over = dict(r.sft)
  if r.cot == "dynamics":
    over["data.tokenizer_dir"] = tokenizer_dir(ctx, r)[0]
  cfg = config_lib.override(pipeline.sft_config(ctx, r.cot), over)
  own = ctx.path(ABLATIONS, "sft", r.name)
  shared = r.name in ("sft_none", "sft_dynamics")
  return (_place(ctx, ctx.path(r.name), own, cfg) if shared else own), cfg


def _finished(workdir: str, config: Any) -> dict[str, Any] | None:
  """The run's summary when it finished with exactly ``config``, else None."""
  summary, saved = os.path.join(workdir, "summary.json"), os.path.join(workdir, "config.json")
  if not (os.path.exists(summary) and os.path.exists(saved)):
    return None
  try:
    from dynvla_jax.train import loop
    ignore = set(loop.RESUMABLE_KEYS) - {"loop.steps"}  # bookkeeping only (progress bars, log cadence)
    if set(config_lib.diff(config_lib.load(type(config), workdir), config)) - ignore:
      return None
  except (ValueError, TypeError, KeyError):
    return None
  with open(summary) as f:
    return json.load(f)


def _ensure_shared(ctx: pipeline.Context, log: Callable[[str], None]) -> None:
  """The pipeline's world cache and FAST tokenizer (cheap); the tokenizer is trained on demand. A workdir
  of another world version is refused (``pipeline.check_world_version``)."""
  from dynvla_jax.actions import fast
  pipeline.check_world_version(ctx.workdir)
  if not os.path.exists(os.path.join(ctx.path("fast"), fast.META_FILE)):
    log("ablate: fitting the shared FAST tokenizer")
    pipeline.fit_fast(ctx)


def _finished_or_train(path: str, cfg: Any, main: Callable[[Any, str], dict[str, Any]], what: str,
                       log: Callable[[str], None]) -> dict[str, Any]:
  """The run's summary if it finished with ``cfg``, else train it with the stage's ``main``."""
  done = _finished(path, cfg)
  if done is not None:
    return done
  log(f"ablate: {what} -> {path}")
  return main(cfg, path)


def train_tokenizer(ctx: pipeline.Context, r: Run, log: Callable[[str], None]) -> dict[str, Any]:
  from dynvla_jax.stages import tokenizer
  path, cfg = tokenizer_dir(ctx, r)
  return _finished_or_train(path, cfg, tokenizer.main, f"tokenizer {r.tokenizer or '(default)'}", log)


def train_sft(ctx: pipeline.Context, r: Run, log: Callable[[str], None]) -> dict[str, Any]:
  from dynvla_jax.stages import sft
  path, cfg = sft_dir(ctx, r)
  return _finished_or_train(path, cfg, sft.main, f"SFT {r.name}", log)


def _metric_cells(overall: Mapping[str, float]) -> list[str]:
  return [f"{100 * overall[k]:.1f}" for k, _ in table.COLUMNS]


def study_table(study: str, rows: Sequence[Mapping[str, Any]]) -> str:
  """Markdown in the paper's format: the study's key columns, extra columns, the PDM sub-scores."""
  keys = list(rows[0]["label"])
  extra = {"horizon": ["CoT tokens", "Latency (ms)"], "cot": ["CoT tokens", "Latency (ms)"],
           "tokens": ["PSNR gain (dB)", "Active codes"], "tokenizer": ["PSNR gain (dB)", "BEV mIoU", "Active codes"]}[study]
  cols = keys + extra + [c for _, c in table.COLUMNS] + ["Valid (%)"]
  lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
  for r in rows:
    cells = [str(r["label"][k]) for k in keys]
    for e in extra:
      cells.append(_extra(e, r))
    cells += _metric_cells(r["overall"]) + [f"{100 * r['validity']:.1f}"]
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines)


def _extra(column: str, r: Mapping[str, Any]) -> str:
  tok = r.get("tokenizer_summary") or {}
  if column == "CoT tokens":
    return str(r["cot_tokens"])
  if column == "Latency (ms)":
    lat = r.get("latency_ms_batch1")
    return f"{lat:.1f}" if isinstance(lat, (int, float)) else "-"
  if column == "PSNR gain (dB)":
    return f"{tok['image']['psnr_gain_db']:+.2f}" if "image" in tok else "-"
  if column == "BEV mIoU":
    return f"{tok['bev']['model']['miou']:.3f}" if "bev" in tok else "-"
  if column == "Active codes":
    codes = tok.get("codes", {})
    return ", ".join(f"{n} {c['active']}/{c['size']}" for n, c in codes.items()) or "-"
  raise ValueError(column)


def run(study: str, preset: str, workdir: str, *, overrides: Sequence[str] = (),
        only: Sequence[str] | None = None, seeds: Sequence[int] | None = None,
        log: Callable[[str], None] = print) -> dict[str, Any]:
  """Train what ``study`` needs in ``workdir``, evaluate, write ablations/<study>.md / .json; return them.

  ``seeds``: the policy-training seeds of the ``seeds`` study (default ``DEFAULT_SEEDS``); ``only``: the
  rows of the other studies (run names).
  """
  if preset not in pipeline.PRESETS:
    raise ValueError(f"--preset: expected one of {pipeline.PRESETS}, got {preset!r}")
  if study == "seeds":
    if only:
      raise ValueError("--runs: not used by the seeds study (it trains every training-stage row); use --seeds")
    return run_seeds(preset, workdir, seeds=DEFAULT_SEEDS if seeds is None else seeds, overrides=overrides,
                     log=log)
  if seeds is not None:
    raise ValueError(f"--seeds: only the seeds study takes seeds, got --study {study!r}")
  selected = runs(study)
  if only:
    unknown = sorted(set(only) - {r.name for r in selected})
    if unknown:
      raise ValueError(f"--runs: unknown {unknown} for study {study!r}; expected from {[r.name for r in selected]}")
    selected = [r for r in selected if r.name in only]
  workdir = os.path.abspath(workdir)
  ctx = pipeline.Context(preset=preset, workdir=workdir, overrides=pipeline.parse_overrides(overrides))
  _ensure_shared(ctx, log)
  rows = []
  for r in selected:
    tok_summary = train_tokenizer(ctx, r, log) if r.cot == "dynamics" else None
    if tok_summary is None and sft_dir(ctx, r)[1].encoder_init:
      train_tokenizer(ctx, r, log)  # no CoT, but its vision starts from the tokenizer's encoder
    s = train_sft(ctx, r, log)
    rows.append({"name": r.name, "label": r.label, "cot": r.cot, "overall": s["overall"],
                 "per_family": s["per_family"], "validity": s["validity"],
                 "format_validity": s["format_validity"], "latency_ms_batch1": s.get("latency_ms_batch1"),
                 "cot_tokens": s["training"].get("cot_tokens", "?"), "count": s["count"],
                 "tokenizer_summary": {k: tok_summary[k] for k in ("image", "bev", "codes") if k in tok_summary}
                 if tok_summary else None, "sft_dir": sft_dir(ctx, r)[0]})
  text = study_table(study, rows)
  out_dir = ctx.path(ABLATIONS)
  os.makedirs(out_dir, exist_ok=True)
  title = {"horizon": "Prediction horizon K of the Dynamics CoT", "tokens": "Dynamics token counts (N_ego, N_env)",
           "tokenizer": "Dynamics Tokenizer design", "cot": "CoT design (and latency)"}[study]
  doc = (f"# Ablation: {title}\n\nPreset `{preset}`, test split of {rows[0]['count']} scenes, SFT models "
         f"(greedy decoding). Sub-scores in %. Latency: batch-1 plan on this machine.\n\n{text}\n")
  with open(os.path.join(out_dir, f"{study}.md"), "w") as f:
    f.write(doc)
  result = {"study": study, "preset": preset, "rows": rows, "table": text}
  with open(os.path.join(out_dir, f"{study}.json"), "w") as f:
    json.dump(result, f, indent=2)
  return result


# The seeds study ------------------------------------------------------------------------------------
def seed_runs(ctx: pipeline.Context, seed: int) -> dict[str, tuple[str, Any]]:
  """(workdir, resolved config) of each of ``SEED_METHODS`` trained with policy seed ``seed``.

  Seed 0 is the pipeline's own configuration, so its runs are the pipeline's directories when those hold
  it; other seeds live under ablations/seeds/<method>_seed<S>. Each RFT run starts from its seed's SFT run.
  """
  if not isinstance(seed, int) or seed < 0:
    raise ValueError(f"--seeds: expected ints >= 0, got {seed!r}")

  def place(name: str, cfg: Any) -> str:
    own = ctx.path(ABLATIONS, "seeds", f"{name}_seed{seed}")
    return _place(ctx, ctx.path(name), own, cfg) if seed == 0 else own

  out: dict[str, tuple[str, Any]] = {}
  for cot in ("none", "dynamics"):
    sft_cfg = config_lib.override(pipeline.sft_config(ctx, cot), {"loop.seed": seed})
    sft_path = place(f"sft_{cot}", sft_cfg)
    rft_cfg = config_lib.override(pipeline.rft_config(ctx, cot), {"loop.seed": seed, "data.sft_dir": sft_path})
    # Resolved for its policy as ``rft.main`` records it (the rollout temperature without CoT), so that a
    # finished pipeline run of seed 0 is recognised and reused rather than trained again under ablations/.
    rft_cfg = dataclasses.replace(rft_cfg, grpo=rft_cfg.grpo.for_policy(sft_cfg.k))
    out[f"sft_{cot}"] = (sft_path, sft_cfg)
    out[f"rft_{cot}"] = (place(f"rft_{cot}", rft_cfg), rft_cfg)
  mlp_cfg = config_lib.override(pipeline.ego_mlp_config(ctx), {"loop.seed": seed})
  out["ego_mlp"] = (place("ego_mlp", mlp_cfg), mlp_cfg)
  return {m: out[m] for m in SEED_METHODS}


def _stage_main(method: str) -> Callable[[Any, str], dict[str, Any]]:
  from dynvla_jax.stages import ego_mlp, rft, sft
  return {"sft": sft.main, "rft": rft.main, "ego": ego_mlp.main}[method.split("_")[0]]


def _mean_sd(values: Sequence[float]) -> tuple[float, float]:
  """Mean and sample standard deviation (0 for one value)."""
  return statistics.fmean(values), statistics.stdev(values) if len(values) > 1 else 0.0


def seeds_table(rows: Mapping[str, Mapping[int, Mapping[str, Any]]]) -> str:
  """Markdown: one line per method; every seed's PDMS, mean +- sd, and the mean sub-scores and validity."""
  from dynvla_jax.stages import evaluate
  seeds = sorted({s for per_seed in rows.values() for s in per_seed})
  cols = (["Method"] + [f"seed {s}" for s in seeds] + ["PDMS mean +- sd"]
          + [f"{c} (mean)" for k, c in table.COLUMNS if k != "pdms"] + ["Valid (%)"])
  lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
  for method, per_seed in rows.items():
    cells = [evaluate.row_name(method)]
    cells += [f"{100 * per_seed[s]['overall']['pdms']:.1f}" if s in per_seed else "-" for s in seeds]
    mean, sd = _mean_sd([100 * r["overall"]["pdms"] for r in per_seed.values()])
    cells.append(f"{mean:.1f} +- {sd:.1f}")
    for k, _ in table.COLUMNS:
      if k != "pdms":
        cells.append(f"{_mean_sd([100 * r['overall'][k] for r in per_seed.values()])[0]:.1f}")
    valid = [r["validity"] for r in per_seed.values() if r.get("validity") is not None]
    cells.append(f"{100 * _mean_sd(valid)[0]:.1f}" if valid else "-")
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines)


def _family_pdms(row: Mapping[str, Any]) -> dict[str, float]:
  """{family: PDMS} of one evaluated row (a stage summary or a pipeline summary row)."""
  return {f: v["pdms"] for f, v in row.get("per_family", {}).items()}


def seeds_family_table(rows: Mapping[str, Mapping[int, Mapping[str, Any]]],
                       baselines: Mapping[str, Mapping[str, float]] | None = None) -> str:
  """Markdown: the mean PDMS over seeds per scenario family (rows) of every method (columns), then the
  untrained ``baselines`` ({row name: {family: PDMS}}, e.g. the expert and constant brake) for scale."""
  from dynvla_jax.stages import evaluate
  families = list(dict.fromkeys(f for per in rows.values() for r in per.values() for f in r.get("per_family", {})))
  baselines = dict(baselines or {})
  cols = ["Family"] + [evaluate.row_name(m) for m in rows] + [evaluate.row_name(b) for b in baselines]
  lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
  for fam in families:
    cells = [fam]
    for per in rows.values():
      vals = [100 * r["per_family"][fam] for r in per.values() if fam in r.get("per_family", {})]
      cells.append(f"{statistics.fmean(vals):.1f}" if vals else "-")
    cells += [f"{100 * b[fam]:.1f}" if fam in b else "-" for b in baselines.values()]
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines)


def _verdict(mean: float, sd: float, n: int) -> str:
  """'holds' / 'does NOT hold' on average when the mean paired difference is more than one standard
  error from 0, else undecided (a seed-to-seed spread that large says nothing either way)."""
  se = sd / n ** 0.5 if n > 1 else float("inf")
  if mean > se:
    return "holds on average"
  if mean < -se:
    return "does NOT hold on average"
  return "undecided: within one standard error of 0"


def seeds_findings(rows: Mapping[str, Mapping[int, Mapping[str, Any]]]) -> list[str]:
  """Per paper ordering: the mean +- sd of the paired PDMS difference over seeds, the seeds in which it
  holds, and a verdict (``_verdict``); then whether Dynamics CoT + RFT has the best mean of the trained
  rows (the ego-status MLP included, as in the report) and in how many seeds it is the best row."""
  from dynvla_jax.stages import evaluate, report
  pdms = {m: {s: 100 * r["overall"]["pdms"] for s, r in per.items()} for m, per in rows.items()}
  out = []
  for better, worse, what in report.PAPER_ORDERINGS:
    common = sorted(set(pdms.get(better, {})) & set(pdms.get(worse, {})))
    if not common:
      continue
    diffs = [pdms[better][s] - pdms[worse][s] for s in common]
    mean, sd = _mean_sd(diffs)
    holds = sum(d > 0 for d in diffs)
    out.append(f"- {what}: {mean:+.1f} +- {sd:.1f} PDMS over {len(common)} seeds, better in {holds} of "
               f"{len(common)} ({_verdict(mean, sd, len(common))}).")
  trained = [m for m in report.TRAINED if m in pdms]
  seeds = sorted(set.intersection(*(set(pdms[m]) for m in trained))) if trained else []
  if "rft_dynamics" in trained and len(trained) > 1 and seeds:
    top = sum(max(trained, key=lambda m: pdms[m][s]) == "rft_dynamics" for s in seeds)
    means = {m: _mean_sd([pdms[m][s] for s in seeds])[0] for m in trained}
    rival = max((m for m in trained if m != "rft_dynamics"), key=means.get)
    mean, sd = _mean_sd([pdms["rft_dynamics"][s] - pdms[rival][s] for s in seeds])
    tail = (f"against the next row, {evaluate.row_name(rival)} ({means[rival]:.1f}): {mean:+.1f} +- {sd:.1f} "
            f"({_verdict(mean, sd, len(seeds))}); DynVLA is the best row in {top} of {len(seeds)} seeds.")
    if means["rft_dynamics"] > means[rival]:
      out.append(f"- Dynamics CoT + RFT has the highest mean PDMS of the trained rows ({means['rft_dynamics']:.1f}); "
                 + tail)
    else:
      out.append(f"- Dynamics CoT + RFT ({means['rft_dynamics']:.1f} mean) is NOT the best trained row on average; "
                 + tail)
  return out


def run_seeds(preset: str, workdir: str, *, seeds: Sequence[int] = DEFAULT_SEEDS, overrides: Sequence[str] = (),
              log: Callable[[str], None] = print) -> dict[str, Any]:
  """The seeds study: train (or reuse) every ``SEED_METHODS`` run per seed, write ablations/seeds.md / .json."""
  if not seeds or len(set(seeds)) != len(seeds):
    raise ValueError(f"--seeds: expected distinct ints >= 0, got {list(seeds)}")
  workdir = os.path.abspath(workdir)
  ctx = pipeline.Context(preset=preset, workdir=workdir, overrides=pipeline.parse_overrides(overrides))
  _ensure_shared(ctx, log)
  train_tokenizer(ctx, Run("sft_dynamics", {}), log)  # the pipeline's tokenizer (every seed's dynamics tokens)
  rows: dict[str, dict[int, dict[str, Any]]] = {m: {} for m in SEED_METHODS}
  dirs: dict[str, dict[int, str]] = {m: {} for m in SEED_METHODS}
  for seed in seeds:
    for method, (path, cfg) in seed_runs(ctx, seed).items():
      s = _finished_or_train(path, cfg, _stage_main(method), f"{method} seed {seed}", log)
      rows[method][seed] = {"overall": s["overall"], "validity": s.get("validity"), "per_family": _family_pdms(s)}
      dirs[method][seed] = path
  text = seeds_table(rows)
  findings = seeds_findings(rows)
  from dynvla_jax.stages import evaluate, report
  # The pipeline's untrained rows, per family, when its report has been written.
  evaluation = (report.load_json(ctx.path("summary.json")) or {}).get("rows", {})
  baselines = {b: _family_pdms(evaluation[b]) for b in evaluate.BASELINES if b in evaluation}
  families = seeds_family_table(rows, baselines)
  out_dir = ctx.path(ABLATIONS)
  os.makedirs(out_dir, exist_ok=True)
  doc = (f"# Ablation: training stages over policy seeds {list(seeds)}\n\nPreset `{preset}`, test split, greedy "
         "decoding; PDMS and sub-scores in %. One tokenizer and one FAST tokenizer (the pipeline's); each seed "
         "trains SFT, RFT (from that seed's SFT) and the ego-status MLP afresh.\n\n"
         f"{text}\n\n" + "\n".join(findings) + "\n\nMean PDMS over the seeds per scenario family (%), with the "
         "pipeline's untrained rows for scale:\n\n" + families + "\n")
  with open(os.path.join(out_dir, "seeds.md"), "w") as f:
    f.write(doc)
  result = {"study": "seeds", "preset": preset, "seeds": list(seeds),
            "rows": {m: {str(s): r for s, r in per.items()} for m, per in rows.items()},
            "dirs": {m: {str(s): d for s, d in per.items()} for m, per in dirs.items()},
            "table": text, "findings": findings, "family_table": families}
  with open(os.path.join(out_dir, "seeds.json"), "w") as f:
    json.dump(result, f, indent=2)
  return result
