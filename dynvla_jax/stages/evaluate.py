"""Evaluation on the test split: trained policies beside the reference planners, in the paper's format.

``evaluate_policy(policy_dir)`` decodes a finished SFT or RFT policy on the test split and scores it
with the PDM Score (NC, DAC, TTC, C, EP, PDMS overall and per scenario family), ADE, the 3 s collision
rate, the format-validity rate and the batch-1 latency (``stages.sft.evaluate``). ``baseline_rows``
scores the expert ("Human"), constant velocity and constant brake on the same scenes, and
``ego_mlp_row`` reads the NAVSIM ego-status MLP run. ``main`` writes one table for all of them
(``python -m experiments.evaluate``); the pipeline builds its report from the same rows.

Figures: ``families_figure`` (PDMS per scenario family, a grouped bar chart) and ``planning_figure``
(the paper's "Dynamics CoT improves planning" figure: the current frame, the future frame the
tokenizer decodes from the *predicted* dynamics tokens, the true future, and the planned vs. expert
trajectories with and without the CoT).

Row dictionaries: {"method", "name", "overall": {metric: fraction}, "per_family", "validity",
"format_validity", "latency_ms_batch1", ...}; metrics are fractions in [0, 1] (ADE in metres) as
``metrics.baselines.evaluate`` returns them; tables print percentages.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax.actions import fast
from dynvla_jax.metrics import baselines
from dynvla_jax.metrics import table
from dynvla_jax.policy import planner as planner_lib
from dynvla_jax.stages import sft
from dynvla_jax.train import checkpoints
from dynvla_jax.train import config as config_lib
from dynvla_jax.world import config as wconfig
from dynvla_jax.world import dataset

# Display names of the rows, in the paper's vocabulary.
ROW_NAMES: dict[str, str] = {
    "expert": "Human (expert)",
    "constant_velocity": "Constant velocity",
    "constant_brake": "Constant brake (3 m/s^2)",
    "ego_mlp": "Ego status MLP",
    "sft_none": "SFT w/o CoT",
    "sft_dynamics": "SFT + Dynamics CoT",
    "rft_none": "SFT w/o CoT + RFT",
    "rft_dynamics": "DynVLA (Dynamics CoT + RFT)",
}
BASELINES: tuple[str, ...] = ("expert", "constant_velocity", "constant_brake")
POLICY_STAGES: tuple[str, ...] = ("sft", "rft")


def row_name(method: str) -> str:
  return ROW_NAMES.get(method, method)


# Policies -------------------------------------------------------------------------------------------
def policy_kind(policy_dir: str) -> dict[str, Any]:
  """The assets of a finished policy run; ValueError naming what was found when it is not one."""
  try:
    assets, step = checkpoints.load_assets(policy_dir)
  except FileNotFoundError as e:
    raise ValueError(f"--policy {policy_dir!r}: expected a finished SFT or RFT workdir, found no checkpoint "
                     f"({e})") from e
  if assets.get("stage") not in POLICY_STAGES:
    raise ValueError(f"--policy {policy_dir!r}: expected a stage 'sft' or 'rft' checkpoint, got stage "
                     f"{assets.get('stage')!r}")
  return {**assets, "step": step}


def method_of(assets: Mapping[str, Any]) -> str:
  """``sft_none``, ``sft_dynamics``, ``rft_none``, ... from a policy's assets."""
  return f"{assets['stage']}_{assets['cot']}" + (f"_k{assets['horizon']}"
                                                  if assets["cot"] == "dynamics" and assets["horizon"] != 2
                                                  else "")


def load_test_data(policy_dir: str, assets: Mapping[str, Any], *, num_test: int = 0,
                   world_cache_dir: str = "") -> tuple[Any, sft.SFTData, sft.SFTConfig]:
  """(test samples, the policy's SFT test data, its SFT config) for ``policy_dir``.

  The token cache of the SFT run is reused (an RFT run reads its SFT run's cache).
  """
  cfg = config_lib.from_dict(sft.SFTConfig, assets["stage_config"])
  if world_cache_dir:
    cfg = config_lib.override(cfg, {"data.world_cache_dir": world_cache_dir})
  w = cfg.world_config()
  n = num_test or cfg.data.num_test or w.num_test
  if n > w.num_test:
    raise ValueError(f"num_test: expected at most the {w.num_test} test scenes of world preset "
                     f"{cfg.data.world_preset!r}, got {n}")
  ds = sft.world_dataset(cfg)
  tok, tok_params, tok_ident = sft.load_tokenizer(cfg)
  fast_dir = assets["fast_dir"] if os.path.isabs(assets["fast_dir"]) else os.path.join(policy_dir,
                                                                                       assets["fast_dir"])
  fast_tok = fast.load(fast_dir)
  cache = cfg.data.cache_dir or os.path.join(assets.get("sft_dir", policy_dir), "data")
  samples = sft.load_samples(ds, "test", n)
  data = sft.build_split(cfg, "test", n, tok, tok_params, tok_ident, fast_tok, cache, samples, ds)
  return samples, data, cfg


def evaluate_policy(policy_dir: str, *, num_test: int = 0, world_cache_dir: str = "",
                    eval_cfg: sft.SFTEvalConfig | None = None, relaxed_fast: bool | None = None
                    ) -> dict[str, Any]:
  """Decode and score a finished SFT / RFT policy on the test split: one row (see the module doc).

  ``eval_cfg`` defaults to the policy's own; ``relaxed_fast`` (when not None) overrides its FAST decoding.
  """
  assets = policy_kind(policy_dir)
  samples, data, cfg = load_test_data(policy_dir, assets, num_test=num_test, world_cache_dir=world_cache_dir)
  ev = eval_cfg or cfg.eval
  if relaxed_fast is not None:
    ev = dataclasses.replace(ev, relaxed_fast=relaxed_fast)
  planner, _ = sft.load(policy_dir, **ev.planner_options())
  t0 = time.perf_counter()
  out = sft.evaluate(planner, samples, data, ev, other=False)
  method = method_of(assets)
  return {"method": method, "name": row_name(method), "policy_dir": os.path.abspath(policy_dir),
          "cot": assets["cot"], "horizon": assets["horizon"], "stage": assets["stage"],
          "world_preset": cfg.data.world_preset, "seconds": time.perf_counter() - t0, **out}


def cot_oracle(policy_dir: str, *, num_test: int = 0, world_cache_dir: str = "",
               own: Mapping[str, Any] | None = None) -> dict[str, Any]:
  """``sft.cot_oracle`` of a finished Dynamics-CoT policy on the test split: PDMS with its own CoT, with the
  true dynamics tokens forced, and with another scene's. ``own``: that policy's row (its stage's
  greedy evaluation), whose scores stand in for a third decoding."""
  assets = policy_kind(policy_dir)
  if not assets["horizon"]:
    raise ValueError(f"--cot-oracle {policy_dir!r}: expected a Dynamics-CoT policy, got one without a CoT")
  samples, data, cfg = load_test_data(policy_dir, assets, num_test=num_test, world_cache_dir=world_cache_dir)
  planner, _ = sft.load(policy_dir, **cfg.eval.planner_options())
  modes = sft.COT_ORACLE_MODES if own is None else tuple(m for m in sft.COT_ORACLE_MODES if m != "own")
  out = sft.cot_oracle(planner, samples, data, cfg.eval.batch_size, modes)
  if own is not None:
    acc = own.get("dynamics_accuracy", {}).get("all")
    out["own"] = sft.oracle_entry(own, own["validity"], own["format_validity"],
                                  None if acc is None else acc * own["format_validity"])
  method = method_of(assets)
  return {"method": method, "name": row_name(method), **{m: out[m] for m in sft.COT_ORACLE_MODES}}


def cot_oracle_table(oracles: Sequence[Mapping[str, Any]]) -> str:
  """PDMS (and CoT-token accuracy) of each policy with its own, the true and another scene's CoT."""
  lines = ["| Model | own CoT | true CoT | another scene's CoT |", "|---|---:|---:|---:|"]
  for o in oracles:
    cells = []
    for m in sft.COT_ORACLE_MODES:
      acc = o[m].get("cot_accuracy")
      cells.append(f"{100 * o[m]['overall']['pdms']:.1f}" + ("" if acc is None else f" ({100 * acc:.0f}%)"))
    lines.append(f"| {o['name']} | " + " | ".join(cells) + " |")
  return "\n".join(lines)


COT_ORACLE_NOTE = ("PDMS on the test split with the CoT each policy writes itself, with the scene's true "
                   "dynamics tokens forced in its place, and with another test scene's (the actions decoded "
                   "on from it); in brackets the share of CoT tokens equal to the true ones. A CoT that "
                   "informs the actions puts the true column well above the other two.")


def risk_table(rows: Sequence[Mapping[str, Any]]) -> str:
  """PDMS, NC and EP of each row read greedily and with the risk-averse speed (a policy's "risk_averse"
  block, the ego MLP's "slowed" one); "" when no row has either."""
  lines = ["| Model | greedy PDMS | risk-averse PDMS | NC | EP | setting |", "|---|---:|---:|---:|---:|---|"]
  for r in rows:
    other = r.get("risk_averse") or r.get("slowed")
    if not other:
      continue
    o = other["overall"]
    setting = (f"speed id at quantile {other['quantile']:g}" if "quantile" in other
               else f"plans slowed to {other['factor']:g} of their speed")
    lines.append(f"| {r['name']} | {100 * r['overall']['pdms']:.1f} | {100 * o['pdms']:.1f} | "
                 f"{100 * o['nc']:.1f} | {100 * o['ep']:.1f} | {setting} |")
  return "\n".join(lines) if len(lines) > 2 else ""


RISK_NOTE = ("The risk-averse readout (not in the paper): a policy's plan takes its mean-speed FAST id at a low "
             "quantile of its own distribution instead of the argmax (eval.risk_quantile), and the ego MLP, "
             "which has no distribution, slows its plans alike everywhere (slow_factor); both settings were "
             "chosen on the val split. PDMS zeroes a collision and only shortens the progress of a slow plan.")


def row_from_summary(policy_dir: str) -> dict[str, Any]:
  """The row a finished SFT / RFT stage already wrote (its summary.json holds ``sft.evaluate``'s output)."""
  assets = policy_kind(policy_dir)
  path = os.path.join(policy_dir, "summary.json")
  if not os.path.exists(path):
    raise ValueError(f"{policy_dir!r}: no summary.json (the stage did not finish its evaluation)")
  with open(path) as f:
    summary = json.load(f)
  method = method_of(assets)
  keep = ("overall", "per_family", "count", "validity", "format_validity", "fast_exact", "latency_ms_batch1",
          "dynamics_accuracy", "decoding", "fallback", "relaxed_fast", "sft", "pdms_gain", "risk_averse",
          "argmax_forward")
  cfg = config_lib.from_dict(sft.SFTConfig, assets["stage_config"])
  return {"method": method, "name": row_name(method), "policy_dir": os.path.abspath(policy_dir),
          "cot": assets["cot"], "horizon": assets["horizon"], "stage": assets["stage"],
          "world_preset": cfg.data.world_preset, **{k: summary[k] for k in keep if k in summary}}


# Baselines ------------------------------------------------------------------------------------------
def baseline_rows(samples: Any, methods: Sequence[str] = BASELINES) -> list[dict[str, Any]]:
  """The reference planners scored on ``samples`` (the same scenes as the policies)."""
  plans = baselines.baseline_plans(samples, jax.random.key(0))
  rows = []
  for m in methods:
    if m not in plans:
      raise ValueError(f"baseline {m!r}: expected one of {tuple(plans)}")
    r = baselines.evaluate(jax.device_get(plans[m]), samples)
    rows.append({"method": m, "name": row_name(m), "overall": r["overall"], "per_family": r["per_family"],
                 "count": r["count"]})
  return rows


def ego_mlp_row(workdir: str, expected_count: int | None = None) -> dict[str, Any]:
  """The ego-status MLP's row from its finished run's summary.json."""
  path = os.path.join(workdir, "summary.json")
  if not os.path.exists(path):
    raise ValueError(f"--ego-mlp {workdir!r}: expected a finished python -m experiments.ego_mlp workdir "
                     f"(no summary.json)")
  with open(path) as f:
    s = json.load(f)
  from dynvla_jax.stages import ego_mlp
  if s.get("method") != ego_mlp.METHOD:
    raise ValueError(f"--ego-mlp {workdir!r}: expected method {ego_mlp.METHOD!r}, got {s.get('method')!r}")
  if expected_count is not None and s.get("count") != expected_count:
    raise ValueError(f"--ego-mlp {workdir!r}: scored on {s.get('count')} test scenes, expected "
                     f"{expected_count} (the policies' test set)")
  return {"method": "ego_mlp", "name": row_name("ego_mlp"), "overall": s["overall"],
          "per_family": s["per_family"], "count": s["count"], **({"slowed": s["slowed"]} if "slowed" in s else {})}


# Tables ---------------------------------------------------------------------------------------------
def main_table(rows: Sequence[Mapping[str, Any]], title: str = "") -> str:
  """NC DAC TTC C EP PDMS in the paper's format, then a table of ADE, 3 s collisions, validity, latency."""
  pdms = table.pdms_table({r["name"]: r["overall"] for r in rows}, title=title)
  width = max(len("Method"), *(len(r["name"]) for r in rows))
  lines = [f"| {'Method':<{width}} |   ADE (m) | Col@3s (%) | Valid (%) | Format (%) | Latency b1 (ms) |",
           "|" + "-" * (width + 2) + "|-----------|------------|-----------|------------|-----------------|"]
  for r in rows:
    o = r["overall"]

    def pct(v):
      return f"{100 * v:10.1f}" if isinstance(v, (int, float)) else f"{'-':>10}"

    lat = r.get("latency_ms_batch1")
    lines.append(f"| {r['name']:<{width}} | {o['ade']:9.2f} | {pct(o['collision_3s'])} | "
                 f"{pct(r.get('validity')):>9} | {pct(r.get('format_validity'))} | "
                 f"{(f'{lat:15.1f}' if isinstance(lat, (int, float)) else f'{chr(45):>15}')} |")
  return pdms + "\n\n" + "\n".join(lines)


def families_table(rows: Sequence[Mapping[str, Any]]) -> str:
  return table.family_table({r["name"]: r["per_family"] for r in rows})


def check_same_scenes(rows: Sequence[Mapping[str, Any]]) -> int:
  """Every row must be scored on the same number of test scenes; returns it."""
  counts = {r["name"]: r.get("count") for r in rows}
  if len(set(counts.values())) > 1:
    raise ValueError(f"rows scored on different test sets (scene counts {counts}); re-evaluate with the "
                     "same --num-samples")
  return next(iter(counts.values()))


# Figures --------------------------------------------------------------------------------------------
def families_figure(rows: Sequence[Mapping[str, Any]], path: str, title: str = "") -> None:
  """PDMS per scenario family, one bar per method (PNG)."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  families = list(rows[0]["per_family"])
  x = np.arange(len(families))
  w = 0.8 / len(rows)
  fig, ax = plt.subplots(figsize=(max(8, 1.3 * len(families)), 4.6))
  for i, r in enumerate(rows):
    ax.bar(x + (i - (len(rows) - 1) / 2) * w, [100 * r["per_family"][f]["pdms"] for f in families], w,
           label=r["name"])
  ax.set_xticks(x, [f.replace("_", "\n") for f in families], fontsize=8)
  ax.set_ylabel("PDMS (%)")
  ax.set_ylim(0, 100)
  ax.grid(axis="y", alpha=0.3)
  # Below the axes, so that no bar hides behind it (every family's bars reach down to 0).
  ax.legend(fontsize=7, ncol=min(4, len(rows)), loc="upper center", bbox_to_anchor=(0.5, -0.16), frameon=False)
  ax.set_title(title or "PDMS per scenario family (test split)")
  fig.tight_layout()
  fig.savefig(path, dpi=110, bbox_inches="tight")
  plt.close(fig)


def planning_figure(policy_dirs: Mapping[str, str], path: str, samples: Any, *, num_examples: int = 4
                    ) -> dict[str, Any]:
  """The paper's "Dynamics CoT improves planning" figure for the given {label: policy workdir}.

  Rows are test scenes (one per family, up to ``num_examples``). Columns: O_t; for every policy with a
  Dynamics CoT, the future frame and BEV its tokenizer decodes from the policy's *predicted* first-step
  dynamics tokens; the true O_{t+1} and BEV_{t+1}; a top-down plot of every policy's plan against the
  expert's. ``samples`` are the test-split world samples the policies were scored on. Returns the indices
  of the scenes drawn and their per-policy ADE.
  """
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  from dynvla_jax.stages import tokenizer as tok_stage
  from dynvla_jax.stages import tokenizer_eval
  from dynvla_jax.viz import world as viz

  fam = np.asarray(samples.family)
  idx = np.asarray([int(np.flatnonzero(fam == f)[0]) for f in np.unique(fam)][:num_examples])
  sub = jax.tree.map(lambda x: np.asarray(x)[idx], samples)
  obs = planner_lib.Observation.from_sample(sub)
  plans, futures = {}, {}
  for label, d in policy_dirs.items():
    assets = policy_kind(d)
    planner, _ = sft.load(d)
    p = planner.plan(obs)
    plans[label] = np.asarray(p.trajectory)
    tok_dir = assets["tokenizer"].get("tokenizer") if isinstance(assets.get("tokenizer"), dict) else None
    if assets["cot"] == "dynamics" and tok_dir:
      tok, params = tok_stage.load(tok_dir)
      tokens = np.asarray(p.dynamics)[:, :planner.vocab.tokens_per_step]  # D_t, the first step
      low, high = (np.asarray(v) for v in tok.config.token_range())
      ok = np.all((tokens >= low) & (tokens < high), axis=-1)  # a malformed sequence has no D_t to draw
      tokens = np.where(ok[:, None], tokens, low)
      obs_t = np.asarray(sub.images)[:, 1]
      bev_t = np.asarray(sub.bev)[:, 0]
      img, bev = tokenizer_eval.decode_batched(tok, params, obs_t, bev_t, tokens, len(idx))
      futures[label] = (img, bev, ok)
  n_cols = 1 + 2 * len(futures) + 2 + 1
  fig, axes = plt.subplots(len(idx), n_cols, figsize=(2.3 * n_cols, 1.9 * len(idx)), squeeze=False)
  ades = {label: np.linalg.norm(plans[label][:, :, :2] - np.asarray(sub.trajectory)[:, :, :2], axis=-1).mean(-1)
          for label in plans}
  for i in range(len(idx)):
    cells = [("O_t " + wconfig.FAMILIES[int(fam[idx[i]])], np.asarray(sub.images)[i, 1])]
    for label, (img, bev, ok) in futures.items():
      if not ok[i]:
        cells += [(f"{label}: malformed dynamics", None), (f"{label}: malformed dynamics", None)]
        continue
      cells.append((f"{label}: predicted O_t+1", tokenizer_eval.to_rgb(img[i]) if img is not None else None))
      cells.append((f"{label}: predicted BEV_t+1", viz.bev_to_rgb(bev[i]) if bev is not None else None))
    cells.append(("GT O_t+1", np.asarray(sub.images)[i, 2]))
    cells.append(("GT BEV_t+1", viz.bev_to_rgb(np.asarray(sub.bev)[i, 1])))
    for j, (title, im) in enumerate(cells):
      ax = axes[i, j]
      if im is not None:
        ax.imshow(im)
      ax.set_title(title, fontsize=6)
      ax.axis("off")
    ax = axes[i, -1]
    one = jax.tree.map(lambda x: x[i], sub)
    colours = ("tab:red", "tab:blue", "tab:orange", "tab:purple")
    viz.plot_top_down(ax, one, view=40.0, extra_trajectories={
        f"{k} (ADE {ades[k][i]:.1f} m)": (v[i], colours[j % len(colours)]) for j, (k, v) in enumerate(plans.items())})
    # Beside the panel: inside it the legend covered the first metres of every plan.
    ax.legend(fontsize=5, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)
    ax.set_title("plans vs. expert", fontsize=6)
  fig.suptitle("Planning with and without Dynamics CoT (test scenes): future decoded from the predicted "
               "dynamics tokens", fontsize=8)
  fig.tight_layout()
  fig.savefig(path, dpi=110, bbox_inches="tight")
  plt.close(fig)
  return {"indices": idx.tolist(), "ade": {k: v.tolist() for k, v in ades.items()}}


# CLI entry point ------------------------------------------------------------------------------------
def main(preset: str, workdir: str, policies: Sequence[str], *, ego_mlp: str = "", num_test: int = 0,
         world_cache_dir: str = "", figures: bool = True, relaxed_fast: bool | None = None,
         oracle: bool = False) -> dict[str, Any]:
  """Evaluate ``policies`` on the test split of world ``preset`` beside the baselines; write DIR/table.md,
  DIR/summary.json and DIR/figures/{families,planning}.png. Returns the summary. ``oracle``: also the
  CoT oracle (``cot_oracle``) of every Dynamics-CoT policy among them."""
  if preset not in wconfig.PRESETS:
    raise ValueError(f"--preset: expected one of {wconfig.PRESETS}, got {preset!r}")
  t0 = time.perf_counter()
  policy_rows = [evaluate_policy(p, num_test=num_test, world_cache_dir=world_cache_dir, relaxed_fast=relaxed_fast)
                 for p in policies]
  for r in policy_rows:
    if r["world_preset"] != preset:
      raise ValueError(f"--policy {r['policy_dir']!r}: trained on world preset {r['world_preset']!r}, "
                       f"expected --preset {preset!r}")
  planning = {r["name"]: r["policy_dir"] for r in policy_rows} if figures else {}
  summary = write_evaluation(policy_rows, preset, workdir, ego_mlp=ego_mlp, num_test=num_test,
                             world_cache_dir=world_cache_dir, figures=figures, planning=planning,
                             seconds_from=t0, oracle=oracle)
  return summary


def write_evaluation(policy_rows: Sequence[Mapping[str, Any]], preset: str, workdir: str, *, ego_mlp: str = "",
                     num_test: int = 0, world_cache_dir: str = "", figures: bool = True,
                     planning: Mapping[str, str] | None = None, seconds_from: float | None = None,
                     oracle: bool = False) -> dict[str, Any]:
  """The evaluation's outputs from the policies' rows (decoded here by ``main``, or read back from their
  stages' summaries by the pipeline): the baselines and the ego-status MLP on the same test scenes,
  DIR/table.md, DIR/figures/families.png, DIR/figures/planning.png for the {label: policy workdir} of
  ``planning`` and DIR/summary.json. Returns the summary. ``oracle``: the CoT oracle (``cot_oracle``) of
  every Dynamics-CoT row goes into the table and the summary (``cot_oracle``)."""
  os.makedirs(os.path.join(workdir, "figures"), exist_ok=True)
  w = wconfig.get_world_config(preset)
  n = policy_rows[0]["count"] if policy_rows else (num_test or w.num_test)
  samples = dataset.WorldDataset(w, world_cache_dir or None).batch("test", 0, n)
  rows = baseline_rows(samples)
  if ego_mlp:
    rows.append(ego_mlp_row(ego_mlp, expected_count=n))
  rows += list(policy_rows)
  check_same_scenes(rows)
  oracles = [cot_oracle(r["policy_dir"], num_test=n, world_cache_dir=world_cache_dir, own=r)
             for r in policy_rows if oracle and r["horizon"]]
  summary = write_tables(rows, workdir, title=f"PDM Score on the synthetic navtest ({n} scenes, preset {preset})",
                         oracles=oracles)
  if figures:
    families_figure(rows, os.path.join(workdir, "figures", "families.png"))
    if planning:
      summary["planning_examples"] = planning_figure(planning, os.path.join(workdir, "figures", "planning.png"),
                                                     samples)
  if seconds_from is not None:
    summary["seconds"] = time.perf_counter() - seconds_from
  write_json(summary, os.path.join(workdir, "summary.json"))
  return summary


def write_tables(rows: Sequence[Mapping[str, Any]], workdir: str, title: str = "",
                 oracles: Sequence[Mapping[str, Any]] = ()) -> dict[str, Any]:
  """DIR/table.md (main + per-family tables, and the CoT oracles if any); returns the summary dict (not
  yet written)."""
  text = main_table(rows, title=title) + "\n\nPDMS per scenario family (%)\n\n" + families_table(rows) + "\n"
  if oracles:
    text += "\nDoes the CoT inform the actions? (PDMS, %)\n\n" + cot_oracle_table(oracles) + "\n\n" + COT_ORACLE_NOTE + "\n"
  risk = risk_table(rows)
  if risk:
    text += "\nThe risk-averse readout (%)\n\n" + risk + "\n\n" + RISK_NOTE + "\n"
  with open(os.path.join(workdir, "table.md"), "w") as f:
    f.write(text)
  out = {"rows": [dict(r) for r in rows], "table": text, "pdms": {r["method"]: r["overall"]["pdms"] for r in rows}}
  if oracles:
    out["cot_oracle"] = {o["method"]: dict(o) for o in oracles}
  return out


def write_json(obj: Any, path: str) -> None:
  """``obj`` as indented JSON (numpy / jax values as Python ones), written atomically."""
  tmp = path + ".tmp"
  with open(tmp, "w") as f:
    json.dump(obj, f, indent=2, default=_jsonable)
  os.replace(tmp, path)


def _jsonable(x: Any) -> Any:
  if isinstance(x, (np.generic,)):
    return x.item()
  if isinstance(x, np.ndarray):
    return x.tolist()
  if isinstance(x, jnp.ndarray):
    return np.asarray(x).tolist()
  return str(x)
