"""Results tables in the paper's format (NC, DAC, TTC, C, EP, PDMS as percentages)."""

from __future__ import annotations

from typing import Mapping

COLUMNS = (("nc", "NC"), ("dac", "DAC"), ("ttc", "TTC"), ("comfort", "C"), ("ep", "EP"), ("pdms", "PDMS"))


def pdms_table(rows: Mapping[str, Mapping[str, float]], title: str = "") -> str:
  """A markdown table: one row per method, sub-scores given as fractions in [0, 1]."""
  width = max([len("Method")] + [len(m) for m in rows])
  head = f"| {'Method':<{width}} | " + " | ".join(f"{c:>5}" for _, c in COLUMNS) + " |"
  rule = "|" + "-" * (width + 2) + "|" + "|".join("-" * 7 for _ in COLUMNS) + "|"
  lines = ([f"**{title}**", ""] if title else []) + [head, rule]
  for method, r in rows.items():
    lines.append(f"| {method:<{width}} | " + " | ".join(f"{100 * r[k]:5.1f}" for k, _ in COLUMNS) + " |")
  return "\n".join(lines)


def family_table(per_method: Mapping[str, Mapping[str, Mapping[str, float]]], metric: str = "pdms") -> str:
  """A markdown table of one metric (percent): rows = scenario families, columns = methods."""
  methods = list(per_method)
  families = list(next(iter(per_method.values())))
  width = max(len("Family"), *(len(f) for f in families))
  head = f"| {'Family':<{width}} | " + " | ".join(f"{m:>{max(5, len(m))}}" for m in methods) + " |"
  rule = "|" + "-" * (width + 2) + "|" + "|".join("-" * (max(5, len(m)) + 2) for m in methods) + "|"
  lines = [head, rule]
  for f in families:
    cells = [f"{100 * per_method[m][f][metric]:{max(5, len(m))}.1f}" for m in methods]
    lines.append(f"| {f:<{width}} | " + " | ".join(cells) + " |")
  return "\n".join(lines)
