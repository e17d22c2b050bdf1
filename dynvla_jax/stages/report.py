"""``WORKDIR/report.md``: the paper's tables for one pipeline run, with PNG figures beside it.

Sections: the main comparison (NC, DAC, TTC, C, EP, PDMS for every trained row and the baselines, then
ADE, 3 s collisions, validity and batch-1 latency), the training-stage ablation (SFT without / with
Dynamics CoT, each without / with RFT) with a plain statement of whether the paper's order holds in
this run, PDMS per scenario family (table and bar chart), the Dynamics Tokenizer (reconstruction and
transfer grids, active codes over training), planning examples with and without the CoT, and the
commit, config and wall time of every stage. ``WORKDIR/summary.json`` holds every row's metrics.

Nothing here is edited by hand: every number is read from the stage summaries of the run.
"""

from __future__ import annotations

import datetime
import json
import os
import shutil
from typing import Any, Mapping, Sequence

from dynvla_jax import files
from dynvla_jax.metrics import table

FIGURES = "figures"
TRAINING_STAGE_ROWS: tuple[tuple[str, bool, bool], ...] = (  # (method, Dynamics CoT, RFT)
    ("sft_none", False, False), ("sft_dynamics", True, False), ("rft_none", False, True),
    ("rft_dynamics", True, True))
TRAINED: tuple[str, ...] = ("ego_mlp", "sft_none", "sft_dynamics", "rft_none", "rft_dynamics")
# The paper's orderings of the training-stage table: (better, worse, what the comparison says).
PAPER_ORDERINGS: tuple[tuple[str, str, str], ...] = (
    ("sft_dynamics", "sft_none", "Dynamics CoT helps SFT"),
    ("rft_dynamics", "rft_none", "Dynamics CoT helps after RFT"),
    ("rft_none", "sft_none", "RFT helps without CoT"),
    ("rft_dynamics", "sft_dynamics", "RFT helps with Dynamics CoT"))


def load_json(path: str) -> dict[str, Any] | None:
  """The JSON at ``path``, or None when there is no such file."""
  if not os.path.exists(path):
    return None
  with open(path) as f:
    return json.load(f)


def training_stage_table(rows: Mapping[str, Mapping[str, Any]]) -> str:
  """The paper's training-stage ablation: one line per (CoT, RFT) combination."""
  lines = ["| SFT | Dynamics CoT | RFT | " + " | ".join(c for _, c in table.COLUMNS) + " |",
           "|:---:|:---:|:---:|" + "|".join("------" for _ in table.COLUMNS) + "|"]
  for method, cot, rft in TRAINING_STAGE_ROWS:
    if method not in rows:
      continue
    o = rows[method]["overall"]
    mark = lambda b: "yes" if b else "-"  # noqa: E731
    lines.append(f"| yes | {mark(cot)} | {mark(rft)} | " + " | ".join(f"{100 * o[k]:.1f}" for k, _ in table.COLUMNS)
                 + " |")
  return "\n".join(lines)


def pair(a: float, b: float) -> tuple[str, str]:
  """Two PDMS values with one decimal, or up to three where one decimal would print a tie that is none."""
  for digits in (1, 2, 3):
    sa, sb = f"{a:.{digits}f}", f"{b:.{digits}f}"
    if sa != sb:
      break
  return sa, sb


def order_findings(rows: Mapping[str, Mapping[str, Any]]) -> list[str]:
  """Sentences saying, with the measured numbers, whether each of the paper's orderings holds."""
  p = {m: 100 * r["overall"]["pdms"] for m, r in rows.items()}
  out = []

  def cmp(better: str, worse: str, what: str) -> None:
    if better in p and worse in p:
      holds = p[better] > p[worse]
      sb, sw = pair(p[better], p[worse])
      out.append(f"- {what}: {sb} vs {sw} PDMS "
                 f"({'holds' if holds else 'does NOT hold in this run'}; the paper: it helps).")

  for better, worse, what in PAPER_ORDERINGS:
    cmp(better, worse, what)
  trained = {m: p[m] for m in TRAINED if m in p}
  if "rft_dynamics" in trained:
    best = max(trained, key=trained.get)
    if best == "rft_dynamics":
      out.append(f"- Dynamics CoT + RFT has the highest PDMS of the trained rows ({trained[best]:.1f}).")
    else:
      ours, theirs = pair(trained["rft_dynamics"], trained[best])
      out.append(f"- Dynamics CoT + RFT ({ours}) is NOT the best trained row in this run: {best} scores "
                 f"{theirs}.")
  return out


def closed_loop_findings(rows: Mapping[str, Mapping[str, Any]]) -> list[str]:
  """The Dynamics CoT's closed-loop comparison (``closed_loop`` summary rows, by table name): DynVLA's
  Driving Score and Success Rate against the no-CoT RFT's on the same routes, when both drove."""
  from dynvla_jax.stages import evaluate
  ours, theirs = (rows.get(evaluate.row_name(m)) for m in ("rft_dynamics", "rft_none"))
  if not ours or not theirs:
    return []
  a, b = ours["driving_score"], theirs["driving_score"]
  sa, sb = pair(a, b)
  return [f"- Dynamics CoT helps after RFT, closed loop: Driving Score {sa} vs {sb} (Success Rate "
          f"{ours['success_rate']:.1f}% vs {theirs['success_rate']:.1f}%; "
          f"{'holds' if a > b else 'does NOT hold in this run'}; the paper: it helps)."]


def oracle_findings(oracles: Sequence[Mapping[str, Any]]) -> list[str]:
  """One sentence per policy: how far the true CoT lifts its PDMS over its own and another scene's."""
  out = []
  for o in oracles:
    own, true, other = (100 * o[m]["overall"]["pdms"] for m in ("own", "true", "other_scene"))
    out.append(f"- {o['name']}: the true dynamics tokens give PDMS {true:.1f}, {true - own:+.1f} over its own "
               f"CoT ({own:.1f}); another scene's give {other:.1f} ({other - own:+.1f}).")
  return out


def _copy_figure(src: str, dst_dir: str, name: str) -> str | None:
  if not os.path.exists(src):
    return None
  os.makedirs(dst_dir, exist_ok=True)
  shutil.copyfile(src, os.path.join(dst_dir, name))
  return f"{FIGURES}/{name}"


def _fmt_seconds(s: float | None) -> str:
  if not isinstance(s, (int, float)):
    return "-"
  s = int(round(s))
  return f"{s // 60}:{s % 60:02d}"


def study_finding(study: Mapping[str, Any], default: str = "sft_dynamics") -> str:
  """One sentence comparing an ablation study with the paper, whose tables all have the default DynVLA
  setting (the run named ``default``: Dynamics CoT, K = 2, (4, 4) tokens, the full tokenizer) on top."""
  rows = [r for r in study.get("rows", []) if r.get("overall")]
  ref = next((r for r in rows if r.get("name") == default), None)
  if ref is None or len(rows) < 2:
    return ""
  label = lambda r: ", ".join(f"{v}" for v in r.get("label", {}).values()) or r["name"]  # noqa: E731
  best = max(rows, key=lambda r: r["overall"]["pdms"])
  pct = lambda r: f"{100 * r['overall']['pdms']:.1f}"  # noqa: E731
  if best is ref:
    return (f"The default ({label(ref)}, {pct(ref)} PDMS) scores highest, as in the paper (holds).")
  return (f"The paper's default ({label(ref)}) scores {pct(ref)} PDMS here, below {label(best)} at {pct(best)}: "
          f"the measured order differs from the paper's.")


def stage_span(state: Mapping[str, Any]) -> float | None:
  """Seconds from the first finished stage's start to the last one's finish (the pipeline's wall clock
  when its stages ran in one invocation; with stages side by side it is less than their sum)."""
  times = []
  for rec in state.get("stages", {}).values():
    if rec.get("status") == "done" and rec.get("started") and rec.get("finished"):
      try:
        start = datetime.datetime.fromisoformat(str(rec["started"]))
        end = datetime.datetime.fromisoformat(str(rec["finished"]))
      except ValueError:  # not a timestamp (e.g. a hand-edited record)
        continue
      times.append((start, end))
  if not times:
    return None
  return (max(e for _, e in times) - min(s for s, _ in times)).total_seconds()


def write(workdir: str, state: Mapping[str, Any]) -> str:
  """Write ``workdir/report.md`` and ``workdir/summary.json`` from the finished stages; returns the path."""
  from dynvla_jax.stages import evaluate, sft

  ev = load_json(os.path.join(workdir, "evaluation", "summary.json"))
  if ev is None:
    raise ValueError(f"{workdir}: no evaluation/summary.json; run the evaluation stage first")
  rows: Sequence[Mapping[str, Any]] = ev["rows"]
  by_method = {r["method"]: r for r in rows}
  fig_dir = os.path.join(workdir, FIGURES)
  figs = {
      "reconstruction": _copy_figure(os.path.join(workdir, "tokenizer", FIGURES, "reconstruction.png"), fig_dir,
                                     "reconstruction.png"),
      "transfer": _copy_figure(os.path.join(workdir, "tokenizer", FIGURES, "transfer.png"), fig_dir, "transfer.png"),
      "codes": _copy_figure(os.path.join(workdir, "tokenizer", FIGURES, "codes.png"), fig_dir, "codes.png"),
      "planning": _copy_figure(os.path.join(workdir, "evaluation", FIGURES, "planning.png"), fig_dir,
                               "planning.png"),
      "families": _copy_figure(os.path.join(workdir, "evaluation", FIGURES, "families.png"), fig_dir,
                               "families.png"),
      "world": _copy_figure(os.path.join(workdir, "world", "contact_sheet.png"), fig_dir, "world.png"),
  }
  tok = load_json(os.path.join(workdir, "tokenizer", "summary.json")) or {}
  n = rows[0].get("count")
  preset = state.get("preset", "?")
  lines = [f"# DynVLA on the built-in world: preset `{preset}`", "",
           f"Commit `{state.get('commit', 'unknown')}`. Test split: {n} scenes of the synthetic navtest, "
           "balanced over the scenario families. Every number below is measured by this run "
           "(`python -m experiments.pipeline`); sub-scores are percentages.", "",
           "## Main comparison", "", evaluate.main_table(rows), "",
           "Latency: median wall time of one batch-1 plan on this machine (CPU unless stated).", "",
           "## Training stages (the paper's ablation)", "", training_stage_table(by_method), "",
           *order_findings(by_method), ""]
  oracles = list((ev.get("cot_oracle") or {}).values())
  if oracles:
    lines += ["## Does the CoT inform the actions?", "", evaluate.cot_oracle_table(oracles), "",
              evaluate.COT_ORACLE_NOTE, "", *oracle_findings(oracles), ""]
  risk = evaluate.risk_table(rows)
  if risk:
    lines += ["## The risk-averse readout", "", risk, "", evaluate.RISK_NOTE, ""]
  lines += ["## PDMS per scenario family", "", evaluate.families_table(rows), ""]
  if figs["families"]:
    lines += [f"![PDMS per family]({figs['families']})", ""]
  lines += ["## Planning with and without Dynamics CoT", ""]
  if figs["planning"]:
    lines += ["Per test scene: the current frame, the future frame and BEV the tokenizer decodes from the "
              "policy's *predicted* first-step dynamics tokens, the true future, and the plans against the "
              "expert's.", "", f"![planning examples]({figs['planning']})", ""]
  lines += ["## Dynamics Tokenizer", ""]
  if tok:
    img, bev, codes = tok.get("image", {}), tok.get("bev", {}), tok.get("codes", {})
    if img:
      lines.append(f"- Decoded future vs. copying the current frame (val): PSNR {img['model']['psnr']:.2f} vs "
                   f"{img['copy']['psnr']:.2f} dB ({img['psnr_gain_db']:+.2f} dB), SSIM {img['model']['ssim']:.3f} "
                   f"vs {img['copy']['ssim']:.3f}.")
    if bev:
      lines.append(f"- BEV mIoU {bev['model']['miou']:.3f} vs {bev['copy']['miou']:.3f} for copying BEV_t.")
    parts = []
    if "token_gain_db" in img:
      parts.append(f"PSNR {img['other_tokens']['psnr']:.2f} dB ({img['token_gain_db']:+.2f} dB from the own tokens)")
    if "token_miou_gain" in bev:
      parts.append(f"BEV mIoU {bev['other_tokens']['miou']:.3f} ({bev['token_miou_gain']:+.3f})")
    if parts:
      lines.append("- Decoded with another scene's tokens: " + ", ".join(parts) + ". Near zero means the "
                   "decoders predict the future from the current view and barely read the dynamics tokens.")
    for name, c in codes.items():
      lines.append(f"- Active codes, {name} codebook: {c['active']}/{c['size']} ({100 * c['active_fraction']:.0f}%, "
                   f"perplexity {c['perplexity']:.1f}).")
    lines.append("")
  for key, caption in (("reconstruction", "reconstructions"), ("transfer", "dynamics transfer"),
                       ("codes", "active codes over training")):
    if figs[key]:
      lines += [f"![{caption}]({figs[key]})", ""]
  closed = load_json(os.path.join(workdir, "closed_loop", "summary.json"))
  if closed and closed.get("rows"):
    from dynvla_jax import closed_loop
    lines += ["## Closed loop (Bench2Drive-style, `closed_loop/`)", "", closed_loop.table_markdown(closed), ""]
    found = closed_loop_findings(closed["rows"])
    if found:
      lines += [*found, ""]
  from dynvla_jax.stages import ablate
  studies = [(name, load_json(os.path.join(workdir, ablate.ABLATIONS, f"{name}.json"))) for name in ablate.STUDIES]
  studies = [(name, st) for name, st in studies if st]
  if studies:
    lines += ["## Ablations (`python -m experiments.ablate`)", ""]
    for name, st in studies:
      lines += [f"**{name}** ([ablations/{name}.md](ablations/{name}.md))", "", st["table"], ""]
      if name == "seeds":  # its own findings: the paper's orderings over seeds
        lines += [*st.get("findings", []), ""]
        if st.get("family_table"):
          lines += ["Mean PDMS over the seeds per scenario family:", "", st["family_table"], ""]
        continue
      finding = study_finding(st)
      if finding:
        lines += [f"- {finding}", ""]
  lines += ["## Stages", "", "| stage | started (UTC) | wall time | commit | config |", "|---|---|---:|---|---|"]
  total = 0.0
  for name, rec in state.get("stages", {}).items():
    if rec.get("status") != "done":
      continue
    total += rec.get("seconds", 0.0)
    cfg = os.path.join(name, "config.json")
    cfg_cell = f"[{cfg}]({cfg})" if os.path.exists(os.path.join(workdir, cfg)) else "-"
    started = str(rec.get("started", "")).replace("+00:00", "").replace("T", " ")
    lines.append(f"| {name} | {started} | {_fmt_seconds(rec.get('seconds'))} | "
                 f"`{str(rec.get('commit', ''))[:12]}` | {cfg_cell} |")
  span = stage_span(state)
  lines += [f"| **sum of the stages' wall times** | | {_fmt_seconds(total)} | | |"]
  if span is not None:
    lines += [f"| **first start to last finish** (stages run side by side with `--jobs 2`) | | "
              f"{_fmt_seconds(span)} | | |"]
  lines += [""]
  if state.get("overrides"):
    lines += ["Overrides: " + " ".join(f"`{o}`" for o in state["overrides"]), ""]
  if figs["world"]:
    lines += ["## The world (test split)", "", f"![contact sheet]({figs['world']})", ""]
  path = os.path.join(workdir, "report.md")
  with open(path, "w") as f:
    f.write("\n".join(lines))
  summary = {"preset": preset, "commit": state.get("commit"), "num_test": n,
             "rows": {r["method"]: {"name": r["name"], "overall": r["overall"], "per_family": r["per_family"],
                                    **{k: r[k] for k in ("validity", "format_validity", "latency_ms_batch1")
                                       if k in r}} for r in rows},
             "pdms": {r["method"]: r["overall"]["pdms"] for r in rows},
             "findings": order_findings(by_method),
             "cot_oracle": {o["method"]: {m: o[m]["overall"]["pdms"] for m in sft.COT_ORACLE_MODES}
                            for o in oracles},
             "tokenizer": {k: tok[k] for k in ("image", "bev", "codes") if k in tok},
             "stage_seconds": {k: v.get("seconds") for k, v in state.get("stages", {}).items()},
             "total_seconds": total, "span_seconds": span, "figures": {k: v for k, v in figs.items() if v}}
  if closed and closed.get("rows"):
    summary["closed_loop"] = {name: {k: r[k] for k in ("driving_score", "success_rate", "abilities") if k in r}
                              for name, r in closed["rows"].items()}
    summary["closed_loop_findings"] = closed_loop_findings(closed["rows"])
  files.atomic_write_text(os.path.join(workdir, "summary.json"), json.dumps(summary, indent=2))
  return path
