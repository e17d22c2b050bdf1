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
from typing import Any, Callable, Mapping, Sequence

from dynvla_jax.metrics import table
from dynvla_jax.stages import pipeline
from dynvla_jax.train import config as config_lib

STUDIES: tuple[str, ...] = ("horizon", "tokens", "tokenizer", "cot")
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
  """The pipeline's world cache and FAST tokenizer (cheap); the tokenizer is trained on demand."""
  from dynvla_jax.actions import fast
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
        only: Sequence[str] | None = None, log: Callable[[str], None] = print) -> dict[str, Any]:
  """Train what ``study`` needs in ``workdir``, evaluate, write ablations/<study>.md / .json; return them."""
  if preset not in pipeline.PRESETS:
    raise ValueError(f"--preset: expected one of {pipeline.PRESETS}, got {preset!r}")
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

