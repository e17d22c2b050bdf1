"""Bench2Drive closed-loop scoring: route score, Driving Score, Success Rate and per-ability success.

DynVLA (seeds/000_4e724676378177d8.txt, Sec. 4) reports Bench2Drive (Jia et al. 2024, "Bench2Drive:
Towards Multi-Ability Benchmarking of Closed-Loop End-To-End Autonomous Driving"), whose route score is
the CARLA leaderboard's (../shared/reference/METRICS.md, section 3):

  route score = route completion (0-100) x product over infractions of penalty ** occurrences
                x (1 - share of the route driven outside the route lanes)

with the penalties pedestrian collision 0.5, vehicle collision 0.6, static / layout collision 0.65,
red light 0.7 and scenario timeout 0.7 (stop signs and emergency vehicles do not exist in the world).
Every occurrence multiplies again, as the leaderboard does. Driving Score = mean route score; Success
Rate = share of routes completed in full with no infraction at all (score exactly 100).

The world's scenario families are mapped onto Bench2Drive's five abilities (``ABILITIES``); lane
following has no ability of its own and only enters DS and SR.

Everything here is plain numpy on per-route records, so the arithmetic is checked on hand-built
episodes (tests/closed_loop/test_bench2drive.py) independently of the simulator.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

# Infraction kinds counted per occurrence, in the order of ``RouteRecord.counts``.
INFRACTIONS: tuple[str, ...] = ("collision_pedestrian", "collision_vehicle", "collision_static",
                                "off_road", "red_light", "timeout")
PENALTIES: dict[str, float] = {
    "collision_pedestrian": 0.5,
    "collision_vehicle": 0.6,
    "collision_static": 0.65,
    # Leaving the drivable area is a collision with the road layout (kerbs, pavements) in CARLA.
    "off_road": 0.65,
    "red_light": 0.7,
    # Scenario timeout / agent blocked: the route was not finished in its time budget.
    "timeout": 0.7,
}

# Bench2Drive's abilities -> the world families that exercise them (``config.FAMILIES`` names).
ABILITIES: dict[str, tuple[str, ...]] = {
    "Merging": ("turn_left", "turn_right"),
    "Overtaking": ("overtaking",),
    "Emergency Brake": ("emergency_brake", "cut_in"),
    "Give Way": ("give_way",),
    "Traffic Sign": ("traffic_light",),
}


def penalty_factor(counts: Mapping[str, int] | Sequence[int]) -> float:
  """Product of the infraction penalties, each raised to its number of occurrences.

  Args:
    counts: occurrences per ``INFRACTIONS`` name (a mapping; missing names count 0) or a sequence in
      ``INFRACTIONS`` order.
  """
  if not isinstance(counts, Mapping):
    counts = np.asarray(counts)
    if counts.shape != (len(INFRACTIONS),):
      raise ValueError(f"counts: expected {len(INFRACTIONS)} entries in the order {INFRACTIONS}, got shape "
                       f"{list(counts.shape)}")
    counts = dict(zip(INFRACTIONS, counts.tolist()))
  unknown = sorted(set(counts) - set(PENALTIES))
  if unknown:
    raise ValueError(f"counts: unknown infraction(s) {unknown}; expected names from {INFRACTIONS}")
  factor = 1.0
  for name, n in counts.items():
    if int(n) < 0:
      raise ValueError(f"counts[{name!r}]: expected an occurrence count >= 0, got {n}")
    factor *= PENALTIES[name] ** int(n)
  return factor


def route_score(completion: float, counts: Mapping[str, int] | Sequence[int],
                outside_share: float = 0.0) -> float:
  """Bench2Drive route score in [0, 100].

  Args:
    completion: route completion as a fraction in [0, 1].
    counts: infraction occurrences (see ``penalty_factor``).
    outside_share: share in [0, 1] of the driven distance outside the route lanes.
  """
  completion, outside_share = float(completion), float(outside_share)  # float64 arithmetic
  if not 0.0 <= completion <= 1.0:
    raise ValueError(f"completion: expected a fraction in [0, 1], got {completion}")
  if not 0.0 <= outside_share <= 1.0:
    raise ValueError(f"outside_share: expected a fraction in [0, 1], got {outside_share}")
  return 100.0 * completion * penalty_factor(counts) * (1.0 - outside_share)


def route_success(completion: float, counts: Mapping[str, int] | Sequence[int],
                  outside_share: float = 0.0) -> bool:
  """Full completion and no infraction of any kind (the route score is exactly 100)."""
  if not isinstance(counts, Mapping):
    counts = dict(zip(INFRACTIONS, np.asarray(counts).tolist()))
  return bool(completion >= 1.0 and all(int(n) == 0 for n in counts.values()) and outside_share <= 0.0)


def summarize(completion: Sequence[float], counts: Sequence[Sequence[int]], outside_share: Sequence[float],
              families: Sequence[str]) -> dict:
  """Driving Score, Success Rate, per-ability and per-family results of a set of routes.

  Args:
    completion: [N] route completion fractions.
    counts: [N, len(INFRACTIONS)] occurrences per route.
    outside_share: [N] shares of distance outside the route lanes.
    families: [N] family name of each route.

  Returns:
    {"driving_score", "success_rate" (both 0-100), "abilities": {ability: success rate 0-100},
     "mean_ability" (mean over the abilities present), "per_family": {family: {"driving_score",
     "success_rate", "completion", "routes"}}, "completion" (mean, 0-100), "infractions": {name:
     occurrences per route}, "routes": N, "scores": [N], "successes": [N]} with plain floats; an ability
     without routes is left out.
  """
  completion = np.asarray(completion, np.float64)
  counts = np.asarray(counts, np.int64)
  outside = np.asarray(outside_share, np.float64)
  families = np.asarray(families)
  n = completion.shape[0]
  if counts.shape != (n, len(INFRACTIONS)) or outside.shape != (n,) or families.shape != (n,):
    raise ValueError(f"summarize: expected completion [N], counts [N, {len(INFRACTIONS)}], outside_share "
                     f"[N], families [N]; got {list(completion.shape)}, {list(counts.shape)}, "
                     f"{list(outside.shape)}, {list(families.shape)}")
  if n == 0:
    raise ValueError("summarize: expected at least one route, got 0")
  scores = np.array([route_score(c, k, o) for c, k, o in zip(completion, counts, outside)])
  success = np.array([route_success(c, k, o) for c, k, o in zip(completion, counts, outside)])
  per_family = {}
  for fam in dict.fromkeys(families.tolist()):
    m = families == fam
    per_family[fam] = {"driving_score": float(scores[m].mean()), "success_rate": float(100 * success[m].mean()),
                       "completion": float(100 * completion[m].mean()), "routes": int(m.sum())}
  abilities = {}
  for ability, fams in ABILITIES.items():
    m = np.isin(families, fams)
    if m.any():
      abilities[ability] = float(100 * success[m].mean())
  return {
      "driving_score": float(scores.mean()),
      "success_rate": float(100 * success.mean()),
      "abilities": abilities,
      "mean_ability": float(np.mean(list(abilities.values()))) if abilities else float("nan"),
      "per_family": per_family,
      "completion": float(100 * completion.mean()),
      "infractions": {name: float(counts[:, i].mean()) for i, name in enumerate(INFRACTIONS)},
      "outside_share": float(outside.mean()),
      "routes": int(n),
      "scores": scores.tolist(),
      "successes": success.tolist(),
  }


def table_markdown(rows: Mapping[str, Mapping], title: str = "") -> str:
  """The paper's Bench2Drive table: DS, SR and success per ability (%), one row per method.

  ``rows`` maps a method name to a ``summarize`` result.
  """
  abilities = [a for a in ABILITIES if any(a in r["abilities"] for r in rows.values())]
  cols = ["DS", "SR (%)"] + abilities + ["Mean"]
  widths = [max(len(c), 5) for c in cols]
  width = max([len("Method")] + [len(m) for m in rows])
  head = f"| {'Method':<{width}} | " + " | ".join(f"{c:>{w}}" for c, w in zip(cols, widths)) + " |"
  rule = "|" + "-" * (width + 2) + "|" + "|".join("-" * (w + 2) for w in widths) + "|"
  lines = ([f"**{title}**", ""] if title else []) + [head, rule]
  for method, r in rows.items():
    vals = [r["driving_score"], r["success_rate"]] + [r["abilities"].get(a, float("nan")) for a in abilities]
    vals.append(r["mean_ability"])
    cells = [f"{v:{w}.1f}" for v, w in zip(vals, widths)]
    lines.append(f"| {method:<{width}} | " + " | ".join(cells) + " |")
  return "\n".join(lines)


def infraction_table(rows: Mapping[str, Mapping]) -> str:
  """Route completion (%), infractions per route and the share outside the route lanes (%), one row per
  method."""
  heads = ("RC (%)", "ped", "veh", "static", "off-road", "red light", "timeout", "outside lanes")
  width = max([len("Method")] + [len(m) for m in rows])
  lines = [f"| {'Method':<{width}} | " + " | ".join(heads) + " |",
           "|" + "-" * (width + 2) + "|" + "|".join("-" * (len(h) + 2) for h in heads) + "|"]
  for method, r in rows.items():
    vals = [r["completion"]] + [r["infractions"][k] for k in INFRACTIONS] + [100 * r["outside_share"]]
    fmt = [".1f"] + [".2f"] * len(INFRACTIONS) + [".1f"]
    cells = [f"{v:{len(h)}{f}}" for v, h, f in zip(vals, heads, fmt)]
    lines.append(f"| {method:<{width}} | " + " | ".join(cells) + " |")
  return "\n".join(lines)
