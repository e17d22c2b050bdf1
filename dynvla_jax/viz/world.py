"""Pictures of the world: BEV colour maps, top-down scene plots and the per-family contact sheet."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from dynvla_jax.world import boxes as boxes_lib  # noqa: E402
from dynvla_jax.world import config as wconfig  # noqa: E402
from dynvla_jax.world import roads  # noqa: E402
from dynvla_jax.world import schema  # noqa: E402
from dynvla_jax.world import text  # noqa: E402
from dynvla_jax.world.vehicle import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH  # noqa: E402

BEV_COLOURS = np.array([[40, 90, 40], [95, 95, 100], [240, 240, 240], [40, 110, 230], [240, 60, 60],
                        [250, 160, 20]], np.uint8)  # by schema.BEV_CLASSES
AGENT_COLOURS = {schema.VEHICLE: "tab:blue", schema.PEDESTRIAN: "tab:red", schema.CYCLIST: "tab:purple",
                 schema.STATIC: "tab:orange"}


def bev_to_rgb(bev: np.ndarray) -> np.ndarray:
  """uint8 class map [..., Hb, Wb] -> RGB [..., Hb, Wb, 3], drawn with forward up (row 0 at the bottom)."""
  rgb = BEV_COLOURS[np.clip(np.asarray(bev), 0, len(BEV_COLOURS) - 1)]
  return rgb[..., ::-1, :, :]


def _take(tree, i):
  import jax
  return jax.tree.map(lambda x: np.asarray(x)[i], tree)


def plot_top_down(ax, sample: schema.Sample, extra_trajectories: dict | None = None, view: float = 60.0):
  """Top-down plot of one (unbatched) sample in the ego frame at t: road, agents, route, expert plan."""
  scene = sample.scene
  polys = roads.polygons(scene.road, spacing=2.0)
  # x forward is drawn upwards, y left is drawn to the left.
  def xy(p):
    return -p[:, 1], p[:, 0]
  for poly in polys["drivable"]:
    ax.fill(*xy(poly), color="0.75", lw=0)
  for _, poly in polys["lanes"]:
    ax.plot(*xy(np.vstack([poly, poly[:1]])), color="white", lw=0.4)
  route = np.asarray(scene.route)
  ax.plot(*xy(route[:, :2]), color="tab:green", lw=0.8, ls="--", label="route")
  box = np.asarray(scene.agent_box)
  valid = np.asarray(scene.agent_valid)
  kinds = np.asarray(scene.agent_type)
  for a in range(box.shape[1]):
    if not valid[0, a]:
      continue
    col = AGENT_COLOURS.get(int(kinds[a]), "k")
    c = np.asarray(boxes_lib.corners(box[0, a]))
    ax.fill(*xy(c), color=col, alpha=0.8, lw=0)
    fut = box[::10, a, :2]
    ax.plot(*xy(fut), ".", color=col, ms=2)
  ego = np.array([EGO_REAR_AXLE_TO_CENTER, 0.0, 0.0, EGO_LENGTH, EGO_WIDTH])
  ax.fill(*xy(np.asarray(boxes_lib.corners(ego))), color="k")
  traj = np.asarray(sample.trajectory)
  ax.plot(*xy(np.vstack([[0, 0], traj[:, :2]])), "-o", color="tab:green", ms=2.5, lw=1.2, label="expert")
  for name, (t, col) in (extra_trajectories or {}).items():
    t = np.asarray(t)
    ax.plot(*xy(np.vstack([[0, 0], t[:, :2]])), "-o", color=col, ms=2, lw=1, label=name)
  ax.set_xlim(-view / 2, view / 2)
  ax.set_ylim(-10, view - 10)
  ax.set_aspect("equal")
  ax.set_xticks([])
  ax.set_yticks([])


def contact_sheet(batch: schema.Sample, path: str, cfg: wconfig.WorldConfig, per_family: int = 1) -> None:
  """PNG with one row per sample: camera frames, BEV frames and a top-down plot with the expert plan."""
  fam = np.asarray(batch.family)
  rows = []
  for f in range(len(wconfig.FAMILIES)):
    rows += list(np.nonzero(fam == f)[0][:per_family])
  n_img, n_bev = cfg.num_images, cfg.num_bev
  cols = n_img + n_bev + 1
  aspect = cfg.image_width / cfg.image_height
  fig_w = 1.6 * (n_img * aspect + n_bev + 1.5)
  fig, axes = plt.subplots(len(rows), cols, figsize=(fig_w, 1.75 * len(rows) + 0.4),
                           gridspec_kw={"width_ratios": [aspect] * n_img + [1] * n_bev + [1.5]}, squeeze=False)
  for r, i in enumerate(rows):
    s = _take(batch, i)
    for j in range(n_img):
      ax = axes[r, j]
      ax.imshow(s.images[j])
      ax.set_xticks([])
      ax.set_yticks([])
      if r == 0:
        ax.set_title(f"O(t{(j - 1) * cfg.frame_dt:+.0f}s)" if j != 1 else "O(t)", fontsize=8)
    for j in range(n_bev):
      ax = axes[r, n_img + j]
      ax.imshow(bev_to_rgb(s.bev[j]), interpolation="nearest")
      ax.set_xticks([])
      ax.set_yticks([])
      if r == 0:
        ax.set_title(f"BEV(t+{j * cfg.frame_dt:.0f}s)", fontsize=8)
    plot_top_down(axes[r, -1], s)
    axes[r, 0].set_ylabel(f"{wconfig.FAMILIES[int(s.family)]}\n{text.decode(s.instruction)[:26]}", fontsize=7)
    if r == 0:
      axes[r, -1].set_title("top-down, t..t+4s", fontsize=8)
  fig.tight_layout(pad=0.3)
  fig.savefig(path, dpi=110)
  plt.close(fig)
