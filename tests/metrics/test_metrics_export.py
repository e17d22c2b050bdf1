"""The plain-numpy export, re-checked with independent geometry (matplotlib.path, numpy polygons)."""

from __future__ import annotations

from matplotlib.path import Path
import numpy as np
import pytest

from dynvla_jax.metrics import export, scenes

CASES = ("clean", "off_road", "head_on", "cone")


def _orient(a, b, c):
  return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0])


def _convex_intersect(p, q):
  """Two convex polygons intersect iff no edge normal of either separates them (numpy, float64)."""
  for poly in (p, q):
    edges = np.roll(poly, -1, axis=0) - poly
    for e in edges:
      n = np.array([-e[1], e[0]])
      if (p @ n).max() < (q @ n).min() or (q @ n).max() < (p @ n).min():
        return False
  return True


def _project(point, line):
  seg = np.diff(line, axis=0)
  cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
  t = np.clip(((point - line[:-1]) * seg).sum(1) / (seg * seg).sum(1), 0, 1)
  d = np.linalg.norm(line[:-1] + t[:, None] * seg - point, axis=1)
  k = np.argmin(d)
  return cum[k] + t[k] * np.linalg.norm(seg[k])


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
  cat = scenes.catalogue()
  out = {}
  root = tmp_path_factory.mktemp("export")
  for name in CASES:
    sc, plan, ego, ref = cat[name]
    paths = export.export_case(root / name, sc, plan, ego, ref)
    assert paths["npz"].exists() and paths["json"].exists()
    out[name] = export.load_case(root / name)
  return out


@pytest.mark.parametrize("name", CASES)
def test_export_rechecks_independently(exported, name):
  arrays, meta = exported[name]
  s = meta["scores"]
  # DAC: every ego corner inside some drivable polygon.
  drivable = [Path(p) for p in export.polygons(arrays, "drivable")]
  corners = arrays["ego_corners"].reshape(-1, 2)
  inside = np.any([p.contains_points(corners, radius=1e-9) for p in drivable], axis=0).reshape(-1, 4)
  non_drivable = ~inside.all(axis=1)
  np.testing.assert_array_equal(non_drivable, arrays["non_drivable"])
  assert s["dac"] == float(not non_drivable.any())
  # NC overlaps: ego polygon vs valid agent polygons at the same time.
  n = arrays["ego_corners"].shape[0]
  overlap = np.array([[arrays["agent_valid"][i, a] and _convex_intersect(arrays["ego_corners"][i],
                                                                          arrays["agent_corners"][i, a])
                       for a in range(arrays["agent_valid"].shape[1])] for i in range(n)])
  np.testing.assert_array_equal(overlap, arrays["nc_overlap"])
  # Progress along the route polyline.
  route = arrays["route"][:, :2]
  raw = max(_project(arrays["ego_centres"][-1], route) - _project(arrays["ego_centres"][0], route), 0.0)
  assert s["progress"] == pytest.approx(raw, abs=1e-3)
  # PDMS from the sub-scores, as the JSON's formula says.
  m = s["nc"] * s["dac"]
  p, p_ref = raw * m, s["reference_raw_progress"] * s["reference_nc"] * s["reference_dac"]
  ep = p / max(p, p_ref) if max(p, p_ref) > 5.0 else (0.0 if m == 0 else 1.0)
  assert s["ep"] == pytest.approx(ep, abs=1e-4)
  assert s["pdms"] == pytest.approx(m * (5 * ep + 5 * s["ttc"] + 2 * s["comfort"]) / 12, abs=1e-4)
  assert set(meta["arrays"]) == set(arrays)


def test_export_known_outcomes(exported):
  assert exported["clean"][1]["scores"]["pdms"] == pytest.approx(1.0)
  assert exported["off_road"][1]["scores"]["dac"] == 0.0
  assert exported["head_on"][1]["scores"]["nc"] == 0.0
  assert exported["cone"][1]["scores"]["nc"] == 0.5
  assert exported["head_on"][0]["ttc_corners"].shape == (41, 4, 4, 2)
