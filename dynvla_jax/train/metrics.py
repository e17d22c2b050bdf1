"""Metrics plumbing: JSON-lines writer, interval reduction, non-finite checks, progress bar.

The train step returns device arrays every step; the loop keeps them and calls ``jax.device_get`` only
at log steps (no implicit host syncs), then ``reduce`` averages scalars and sums arrays (code counts)
over the interval, ``find_non_finite`` looks for the first bad step and term, and ``MetricsWriter``
appends one line to ``WORKDIR/metrics.jsonl`` (big_vision's metrics file).
"""

from __future__ import annotations

import json
import math
import os
from typing import Any, Iterable, Sequence

import numpy as np

METRICS_FILE = "metrics.jsonl"


class NonFiniteLossError(FloatingPointError):
  """A loss term became NaN or inf. ``step`` counts optimizer steps from 1 (as metrics.jsonl does)."""

  def __init__(self, step: int, term: str, value: float, last_checkpoint: int | None, directory: str):
    self.step, self.term, self.value, self.last_checkpoint = step, term, value, last_checkpoint
    ck = f"step {last_checkpoint}" if last_checkpoint is not None else "none"
    super().__init__(f"non-finite loss term {term!r} = {value} at step {step}; the run stopped without "
                     f"saving it, last good checkpoint: {ck} (in {directory})")


def find_non_finite(step_metrics: Sequence[tuple[int, dict[str, Any]]], terms: Sequence[str]
                    ) -> tuple[int, str, float] | None:
  """First (step, term, value) whose value is not finite; ``terms`` are checked in order, then "loss"."""
  keys = [t for t in terms if t != "loss"] + ["loss"]
  for step, m in step_metrics:
    for k in keys:
      if k in m:
        v = np.asarray(m[k])
        if v.size and not np.all(np.isfinite(v)):
          return step, k, float(v.reshape(-1)[~np.isfinite(v.reshape(-1))][0])
  return None


def reduce(step_metrics: Sequence[dict[str, Any]]) -> dict[str, Any]:
  """Average scalars, sum arrays (e.g. per-code counts) over an interval of host metrics."""
  out: dict[str, Any] = {}
  for k in step_metrics[0]:
    vals = [np.asarray(m[k]) for m in step_metrics]
    if vals[0].ndim == 0:
      out[k] = float(np.mean(np.stack(vals)))
    else:
      out[k] = np.sum(np.stack(vals), axis=0)
  return out


def _jsonable(v: Any) -> Any:
  if isinstance(v, np.ndarray):
    return v.tolist()
  if isinstance(v, (np.floating, float)):
    v = float(v)
    return v if math.isfinite(v) else str(v)
  if isinstance(v, np.integer):
    return int(v)
  return v


class MetricsWriter:
  """Appends JSON lines to ``WORKDIR/metrics.jsonl``; on resume, drops lines past the resumed step.

  Dropping the lines a crashed run wrote after its last checkpoint keeps the file equal to the one
  an uninterrupted run writes.
  """

  def __init__(self, workdir: str, resume_step: int = 0, tensorboard: bool = False):
    os.makedirs(workdir, exist_ok=True)
    self.path = os.path.join(workdir, METRICS_FILE)
    kept = [r for r in read(self.path) if r.get("step", 0) <= resume_step] if resume_step else []
    with open(self.path, "w") as f:
      for r in kept:
        f.write(json.dumps(r) + "\n")
    self._tb = None
    if tensorboard:
      try:
        from tensorboardX import SummaryWriter  # optional dependency
        self._tb = SummaryWriter(os.path.join(workdir, "tensorboard"))
      except ImportError:
        print("metrics: tensorboard requested but tensorboardX is not installed; writing JSON lines only")

  def write(self, step: int, metrics: dict[str, Any]) -> None:
    row = {"step": int(step), **{k: _jsonable(v) for k, v in metrics.items()}}
    with open(self.path, "a") as f:
      f.write(json.dumps(row) + "\n")
    if self._tb is not None:
      for k, v in metrics.items():
        if np.ndim(v) == 0 and isinstance(v, (int, float, np.number)):
          self._tb.add_scalar(k, float(v), step)

  def close(self) -> None:
    if self._tb is not None:
      self._tb.close()


def read(path: str) -> list[dict[str, Any]]:
  """All rows of a metrics.jsonl file ([] if it does not exist)."""
  if not os.path.exists(path):
    return []
  with open(path) as f:
    return [json.loads(line) for line in f if line.strip()]


def format_postfix(metrics: dict[str, Any], keys: Iterable[str]) -> dict[str, str]:
  """Short strings for the tqdm postfix."""
  out = {}
  for k in keys:
    if k in metrics and np.ndim(metrics[k]) == 0:
      v = float(metrics[k])
      out[k.replace("loss/", "")] = f"{v:.4g}"
  return out
