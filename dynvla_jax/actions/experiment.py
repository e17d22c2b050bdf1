"""The FAST tokenizer stage: fit on the train split, measure round trips on the test split.

DynVLA (seeds/000_4e724676378177d8.txt, App. B) uses a FAST tokenizer (Pertsch et al. 2025) with 2048
action ids. ``main(config, workdir)`` fits one on the world's train trajectories for each scale in
``config.scales``, encodes and decodes the test split, and writes

  workdir/summary.json              token counts (mean, max) and round-trip errors (ADE, max, FDE, heading)
                                    per scale, the naive-binning reference, the targets, optionally the
                                    representation study (``compare``)
  workdir/fast_error_vs_tokens.png  round-trip ADE against mean tokens per trajectory
  workdir/tokenizer/                the tokenizer at the default scale (``fast.load`` reads it)
  workdir/cache/test_tokens.npz     the test split's ids through ``cache.encode_cached``
  workdir/config.json               the resolved config

``experiments/fast.py`` is the command line.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from typing import Any

import numpy as np

from dynvla_jax import checks
from dynvla_jax.actions import cache, fast, synthetic

SOURCES: tuple[str, ...] = ("world", "synthetic")
NAIVE_TOKENS = fast.HORIZON * fast.POSE_DIM  # one token per pose and dimension: 24


_check = checks.checker("ExperimentConfig")


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
  """What ``main`` fits and measures."""

  fast: fast.FastConfig = fast.FastConfig()  # the tokenizer; its scale is the default one
  world_preset: str = "tiny"  # dynvla_jax.world.config preset the trajectories come from
  source: str = "world"  # "world" (the dataset) or "synthetic" (kinematic stand-in, no images)
  num_train: int | None = None  # training trajectories; None: the world preset's num_train
  num_test: int | None = None  # test trajectories; None: the world preset's num_test
  scales: tuple[float, ...] = (5.0, 10.0, 20.0, 30.0, 40.0)  # scales measured (the issue asks 5, 10, 20)
  compare: bool = False  # also run the representation study (every representation x compare_scales)
  compare_scales: tuple[float, ...] = (5.0, 10.0, 20.0, 40.0, 80.0)
  ade_target: float = 0.1  # m; the round-trip target at the default scale
  tokens_goal: float = 16.0  # the goal for mean tokens per trajectory (must beat 24)
  heading_target: float = 0.1  # rad; the study recommends only representations whose worst heading
  # error at the default scale is below this (a path-derived heading can flip near stops)
  naive_bins: int = 256  # bins per dimension of the naive-binning reference (RT-2 / OpenVLA style)
  synthetic_seed: int = 0  # seed of the synthetic source (the test split uses seed + 1)
  world_cache_dir: str | None = None  # read / fill the world's shard cache here instead of regenerating

  def __post_init__(self):
    _check(isinstance(self.fast, fast.FastConfig), "fast", "a FastConfig", type(self.fast).__name__)
    _check(self.source in SOURCES, "source", f"one of {SOURCES}", self.source)
    for f in ("num_train", "num_test"):
      v = getattr(self, f)
      _check(v is None or (isinstance(v, int) and v >= 2), f, "None or an int >= 2", v)
    for f in ("scales", "compare_scales"):
      v = getattr(self, f)
      _check(isinstance(v, tuple) and len(v) > 0 and all(0.1 <= s <= 1000 for s in v), f,
             "a non-empty tuple of scales in [0.1, 1000]", v)
    _check(0.0 < self.ade_target <= 10.0, "ade_target", "a number in (0, 10] (m)", self.ade_target)
    _check(0.0 < self.tokens_goal <= NAIVE_TOKENS, "tokens_goal", f"a number in (0, {NAIVE_TOKENS}]",
           self.tokens_goal)
    _check(0.0 < self.heading_target <= math.pi, "heading_target", "a number in (0, pi] (rad)",
           self.heading_target)
    _check(isinstance(self.naive_bins, int) and 2 <= self.naive_bins <= 65536, "naive_bins",
           "an int in [2, 65536]", self.naive_bins)

  def replace(self, **overrides: Any) -> "ExperimentConfig":
    valid = {f.name for f in dataclasses.fields(self)}
    unknown = sorted(set(overrides) - valid)
    if unknown:
      raise ValueError(f"unknown ExperimentConfig field(s) {unknown}; valid fields: {sorted(valid)}")
    return dataclasses.replace(self, **overrides)

  def to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)


def get_experiment_config(preset: str, **overrides: Any) -> ExperimentConfig:
  """The stage config of a preset: the FAST preset of that name on the world preset of that name."""
  cfg = ExperimentConfig(fast=fast.get_config(preset), world_preset=preset)
  return cfg.replace(**overrides) if overrides else cfg


def load_trajectories(config: ExperimentConfig, split: str) -> np.ndarray:
  """float32 [N, 8, 3] ground-truth trajectories of ``split`` ("train" or "test")."""
  # Imported here: the world package is heavy (JAX renderers) and the synthetic source needs none of it.
  from dynvla_jax.world import config as wconfig

  wcfg = wconfig.get_world_config(config.world_preset)
  n = {"train": config.num_train, "test": config.num_test}[split] or wcfg.split_size(split)
  if config.source == "synthetic":
    seed = config.synthetic_seed + (0 if split == "train" else 1)
    return synthetic.trajectories(n, seed)
  try:
    from dynvla_jax.world import dataset  # noqa: PLC0415 (lazy on purpose, see above)
  except ImportError as e:
    raise RuntimeError(f"the world dataset is not importable ({e}); run with --source synthetic") from e

  ds = dataset.WorldDataset(wcfg, config.world_cache_dir) if config.world_cache_dir else None
  out = []
  # Chunks of one compiled generator call: only trajectories are kept, images are dropped at once.
  for start in range(0, n, wcfg.gen_batch):
    size = min(wcfg.gen_batch, n - start)
    batch = ds.batch(split, start, size) if ds else dataset.generate(wcfg, split, start=start, size=size)
    out.append(np.asarray(batch.trajectory, np.float32))
  return np.concatenate(out, axis=0)


def _tokens_at(ades: list[float], tokens: list[float], target: float) -> float | None:
  """``tokens`` (or any positive quantity measured with ``ades``) at ADE = target.

  Interpolates log(tokens) against log(ADE) between the two measurements that bracket the target;
  None when no pair does.
  """
  pts = sorted(zip(ades, tokens))
  for (a0, t0), (a1, t1) in zip(pts, pts[1:]):
    if a0 <= target <= a1 and a1 > a0:
      w = (math.log(target) - math.log(a0)) / (math.log(a1) - math.log(a0))
      return float(math.exp((1 - w) * math.log(t0) + w * math.log(t1)))
  return None


def _measure(train: np.ndarray, test: np.ndarray, cfg: fast.FastConfig) -> dict[str, Any]:
  tok = fast.fit(train, cfg)
  res = fast.round_trip_errors(tok, test)
  res["train_tokens_mean"] = fast.round_trip_errors(tok, train)["tokens_mean"]
  res["alphabet_size"] = tok.alphabet_size
  res["num_tokens"] = tok.num_tokens
  return res


def compare_representations(train: np.ndarray, test: np.ndarray, config: ExperimentConfig) -> dict[str, Any]:
  """Round trips of every representation at ``config.compare_scales``, and tokens at ADE = target."""
  out: dict[str, Any] = {}
  for rep in fast.REPRESENTATIONS:
    rows = {}
    for s in config.compare_scales:
      try:
        rows[_scale_key(s)] = _measure(train, test, config.fast.replace(representation=rep, scale=s))
      except ValueError as e:  # the alphabet outgrew the vocabulary at this scale
        rows[_scale_key(s)] = {"error": str(e)}
    ok = [r for r in rows.values() if "error" not in r]
    at_default = _measure(train, test, config.fast.replace(representation=rep))
    out[rep] = {
        "scales": rows,
        "tokens_at_ade_target": _tokens_at([r["ade_m"] for r in ok], [r["tokens_mean"] for r in ok],
                                           config.ade_target),
        "heading_max_rad_at_default_scale": at_default["heading_max_rad"],
    }
  ranked = [(v["tokens_at_ade_target"], k) for k, v in out.items() if v["tokens_at_ade_target"] is not None]
  safe = [(t, k) for t, k in ranked if out[k]["heading_max_rad_at_default_scale"] <= config.heading_target]
  return {
      "by_representation": out,
      # Position only: fewest tokens at the target ADE.
      "fewest_tokens_at_ade_target": min(ranked)[1] if ranked else None,
      # The criterion behind FastConfig's default: the same, among representations whose heading holds.
      "recommended": min(safe)[1] if safe else None,
      "criterion": f"fewest mean tokens at ADE = {config.ade_target} m among representations with "
                   f"heading max error <= {config.heading_target} rad at scale {config.fast.scale:g}",
  }


def _scale_key(s: float) -> str:
  return f"{s:g}"


def _plot(path: str, summary: dict[str, Any], config: ExperimentConfig) -> None:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, ax = plt.subplots(figsize=(6.4, 4.4))
  study = summary.get("representations", {}).get("by_representation", {})
  for rep, v in study.items():
    pts = [(r["tokens_mean"], r["ade_m"]) for r in v["scales"].values() if "error" not in r]
    if rep != config.fast.representation and pts:
      ax.plot(*zip(*pts), "o--", alpha=0.5, label=f"{rep} (study)")
  rows = summary["scales"]
  xs = [r["tokens_mean"] for r in rows.values()]
  ys = [r["ade_m"] for r in rows.values()]
  ax.plot(xs, ys, "o-", color="k", lw=2, label=f"{config.fast.representation} (default)")
  for s, x, y in zip(rows, xs, ys):
    ax.annotate(f"scale {s}", (x, y), textcoords="offset points", xytext=(5, 5), fontsize=8)
  nb = summary["naive_binning"]
  ax.plot([NAIVE_TOKENS], [nb["ade_m"]], "s", color="tab:red",
          label=f"naive binning ({config.naive_bins} bins)")
  ax.axhline(config.ade_target, color="tab:green", ls=":", label=f"ADE target {config.ade_target} m")
  ax.axvline(config.tokens_goal, color="tab:gray", ls=":", label=f"token goal {config.tokens_goal:g}")
  ax.set_xlabel("mean FAST tokens per trajectory (test split)")
  ax.set_ylabel("round-trip ADE (m, test split)")
  ax.set_yscale("log")
  ids = f"V={config.fast.vocab_size}" if config.fast.bpe else "no BPE"
  ax.set_title(f"FAST round trip: {summary['source']} / {config.world_preset}, {ids}")
  ax.grid(True, which="both", alpha=0.3)
  ax.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)


def main(config: ExperimentConfig, workdir: str, overwrite: bool = False) -> dict[str, Any]:
  """Runs the stage; returns the summary it writes to ``workdir/summary.json``.

  Raises:
    FileExistsError: ``workdir`` already holds a summary and ``overwrite`` is False.
  """
  summary_path = os.path.join(workdir, "summary.json")
  if os.path.exists(summary_path) and not overwrite:
    raise FileExistsError(f"{summary_path} exists; pass --overwrite to replace this run")
  t0 = time.time()
  train = load_trajectories(config, "train")
  test = load_trajectories(config, "test")
  t_data = time.time() - t0
  os.makedirs(workdir, exist_ok=True)
  with open(os.path.join(workdir, "config.json"), "w") as f:
    json.dump(config.to_dict(), f, indent=2)

  scales = sorted(set(config.scales) | {config.fast.scale})
  rows = {_scale_key(s): _measure(train, test, config.fast.replace(scale=s)) for s in scales}
  default = rows[_scale_key(config.fast.scale)]
  meeting = [s for s in scales if rows[_scale_key(s)]["ade_m"] <= config.ade_target]
  naive_ade, naive_max = fast.naive_binning_error(train, test, config.naive_bins)
  summary: dict[str, Any] = {
      "source": config.source,
      "world_preset": config.world_preset,
      "num_train": int(train.shape[0]),
      "num_test": int(test.shape[0]),
      "representation": config.fast.representation,
      "vocab_size": config.fast.vocab_size,
      "bpe": config.fast.bpe,  # False: one id per symbol, the ids per scale are its "num_tokens"
      "default_scale": config.fast.scale,
      "scales": rows,
      "default": default,
      "naive_binning": {"tokens_per_trajectory": NAIVE_TOKENS, "bins": config.naive_bins,
                        "ade_m": naive_ade, "max_error_m": naive_max},
      "targets": {
          "ade_m": config.ade_target,
          "tokens_mean_below": NAIVE_TOKENS,
          "tokens_goal": config.tokens_goal,
          "ade_met_at_default_scale": default["ade_m"] <= config.ade_target,
          "tokens_met_at_default_scale": default["tokens_mean"] < NAIVE_TOKENS,
          "tokens_goal_met_at_default_scale": default["tokens_mean"] <= config.tokens_goal,
          "smallest_measured_scale_meeting_ade": min(meeting) if meeting else None,
          # ADE falls roughly as a power of the scale: interpolate log ADE against log scale.
          "scale_at_ade_target_interpolated": _tokens_at(
              [rows[_scale_key(s)]["ade_m"] for s in scales], list(scales), config.ade_target),
      },
      "data_stats": {
          "x_final_m": [float(np.quantile(test[:, -1, 0], q)) for q in (0.0, 0.5, 1.0)],
          "abs_y_max_m": float(np.abs(test[..., 1]).max()),
          "abs_heading_max_rad": float(np.abs(test[..., 2]).max()),
      },
  }
  if config.compare:
    summary["representations"] = compare_representations(train, test, config)

  # The default-scale tokenizer is the stage's product: save it and push the test split through the cache.
  tok = fast.fit(train, config.fast)
  tok.save(os.path.join(workdir, "tokenizer"))
  reloaded = fast.load(os.path.join(workdir, "tokenizer"))
  ids, lengths = cache.encode_cached(reloaded, test, os.path.join(workdir, "cache", "test_tokens.npz"))
  summary["tokenizer_fingerprint"] = tok.fingerprint
  fresh_ids, fresh_lengths = tok.encode_batch(test)
  summary["saved_tokenizer_reproduces_ids"] = bool(
      np.array_equal(ids, fresh_ids) and np.array_equal(lengths, fresh_lengths))
  summary["timing_s"] = {"data": t_data, "total": time.time() - t0}

  _plot(os.path.join(workdir, "fast_error_vs_tokens.png"), summary, config)
  tmp = summary_path + ".tmp"
  with open(tmp, "w") as f:
    json.dump(summary, f, indent=2)
  os.replace(tmp, summary_path)
  return summary
