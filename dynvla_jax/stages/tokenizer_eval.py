"""Evaluation and figures of stage 1 (the Dynamics Tokenizer), on the val split.

Metrics (``evaluate``), each against the trivial baseline the tokens must beat:
  image   MSE, PSNR, SSIM of the decoded O_{t+1} vs. "copy the current frame O_t";
  BEV     mIoU and pixel accuracy of argmax BEV_{t+1} vs. "copy the current BEV_t";
  action  MAE / RMSE of the action head vs. "predict the val-mean motion";
  codes   active codes, share of the codebook and perplexity per codebook, over all val pairs.
  image / BEV ``other_tokens``: the same decoders fed another scene's tokens (the batch's tokens rolled
          by half a batch, so from another clip). A decoder that reads the dynamics tokens does worse
          with them; ``token_gain_db`` / ``token_miou_gain`` (own tokens minus another scene's) is what
          the tokens themselves contribute, while the gains over copying also count what the decoders
          predict from the current view alone.
The per-batch function is jitted and returns sums (big_vision's evaluator pattern); the host reduces.

Figures (``write_figures``, PNG under WORKDIR/figures/), after the paper's figures:
  reconstruction.png  current / decoded future / ground-truth future, image and BEV (paper Fig. 7);
  transfer.png        scene A's tokens decoded on scene B: ego only, env only, both (paper Fig. 6);
  codes.png           active codes over training, decouple on vs. off when both runs exist (Fig. 5);
  losses.png          loss terms over training.
"""

from __future__ import annotations

import functools
import glob
import json
import os
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from dynvla_jax.models import dynamics_tokenizer as dt  # noqa: E402
from dynvla_jax.models import perceptual  # noqa: E402
from dynvla_jax.models import vq as vq_lib  # noqa: E402
from dynvla_jax.train import metrics as metrics_lib  # noqa: E402
from dynvla_jax.viz import world as viz_world  # noqa: E402
from dynvla_jax.world import schema  # noqa: E402

_PSNR_MSE_FLOOR = 1e-6  # per-image PSNR is capped at 60 dB (identical frames would give +inf)


def psnr(mse: jax.Array) -> jax.Array:
  """Per-image PSNR in dB of images in [0, 1] from their MSE, capped at 60 dB."""
  return -10.0 * jnp.log10(jnp.maximum(mse, _PSNR_MSE_FLOOR))


def confusion(pred: jax.Array, target: jax.Array, c: int) -> jax.Array:
  """[C, C] counts, rows = target class, columns = predicted class."""
  idx = target.reshape(-1).astype(jnp.int32) * c + pred.reshape(-1).astype(jnp.int32)
  return jnp.bincount(idx, length=c * c).reshape(c, c).astype(jnp.float32)


@functools.partial(jax.jit, static_argnums=0)
def _eval_batch(module: dt.DynamicsTokenizer, params: Any, batch: Any, mask: jax.Array
                ) -> dict[str, jax.Array]:
  """Sums over the valid (mask) examples of one padded batch, plus per-example tokens and actions."""
  c = module.config
  out, aux = module.apply({"params": params}, batch.obs_t, batch.obs_t1, batch.bev_t)
  res = {"tokens": aux["tokens"], "count": jnp.sum(mask)}
  other = jnp.roll(aux["tokens"], batch.obs_t.shape[0] // 2, axis=0)  # another clip's tokens (clip-major)
  other_img, other_bev = module.apply({"params": params}, batch.obs_t, batch.bev_t, other,
                                      method=dt.DynamicsTokenizer.decode)
  if c.image_branch:
    cur = dt.image_to_float(batch.obs_t) * 0.5 + 0.5
    gt = dt.image_to_float(batch.obs_t1) * 0.5 + 0.5
    pred = jnp.clip(out["image"], -1.0, 1.0) * 0.5 + 0.5
    pred_other = jnp.clip(other_img, -1.0, 1.0) * 0.5 + 0.5
    for name, x in (("model", pred), ("copy", cur), ("other_tokens", pred_other)):
      mse = jnp.mean((x - gt) ** 2, axis=(1, 2, 3))
      res[f"image/{name}/mse"] = jnp.sum(mse * mask)
      res[f"image/{name}/psnr"] = jnp.sum(psnr(mse) * mask)
      res[f"image/{name}/ssim"] = jnp.sum(perceptual.ssim(x, gt) * mask)
  if c.bev_branch:
    pred = jnp.argmax(out["bev_logits"], axis=-1)
    m = mask.astype(jnp.int32)[:, None, None]
    # Masked-out examples are sent to an extra class row that is dropped afterwards.
    k = c.num_bev_classes
    gt = jnp.where(m > 0, batch.bev_t1.astype(jnp.int32), k)
    res["bev/model/confusion"] = confusion(pred, gt, k + 1)[:k, :k]
    res["bev/copy/confusion"] = confusion(batch.bev_t.astype(jnp.int32), gt, k + 1)[:k, :k]
    res["bev/other_tokens/confusion"] = confusion(jnp.argmax(other_bev, axis=-1), gt, k + 1)[:k, :k]
  if c.decouple:
    res["action"] = out["action"]
  return res


def miou(conf: np.ndarray) -> tuple[float, float, list[float]]:
  """Confusion [C, C] -> (mean IoU over classes present, pixel accuracy, IoU per class (nan if absent))."""
  tp = np.diag(conf)
  union = conf.sum(0) + conf.sum(1) - tp
  iou = np.where(union > 0, tp / np.maximum(union, 1), np.nan)
  return float(np.nanmean(iou)), float(tp.sum() / max(conf.sum(), 1)), [float(x) for x in iou]


def evaluate(tok: dt.Tokenizer, params: Any, clips: Any, cfg: Any) -> dict[str, Any]:
  """Metrics of the tokenizer on every (clip, j) pair of ``clips`` (see the module docstring)."""
  from dynvla_jax.stages import tokenizer as stage

  c = tok.config
  clip, j = clips.all_pairs(cfg.max_pairs)
  n, bs = len(clip), cfg.batch_size
  sums: dict[str, Any] = {}
  tokens, actions = [], []
  for start in range(0, n, bs):
    idx = np.arange(start, start + bs)
    mask = (idx < n).astype(np.float32)
    idx = np.minimum(idx, n - 1)  # pad the last batch by repeating; fixed shape = one compile
    batch = clips.pairs(clip[idx], j[idx])
    stage.check_batch(batch, c)
    res = jax.device_get(_eval_batch(tok.module, params, batch, jnp.asarray(mask)))
    valid = mask > 0
    tokens.append(res.pop("tokens")[valid])
    if "action" in res:
      actions.append(res.pop("action")[valid])
    for k, v in res.items():
      sums[k] = sums.get(k, 0.0) + v
  count = float(sums.pop("count"))
  out: dict[str, Any] = {"num_pairs": int(count), "num_clips": int(len(clips))}
  if c.image_branch:
    img = {}
    for name in ("model", "copy", "other_tokens"):
      img[name] = {m: float(sums[f"image/{name}/{m}"] / count) for m in ("mse", "psnr", "ssim")}
      img[name]["psnr_of_mean_mse"] = float(-10 * np.log10(max(img[name]["mse"], _PSNR_MSE_FLOOR)))
    img["psnr_gain_db"] = img["model"]["psnr"] - img["copy"]["psnr"]
    img["token_gain_db"] = img["model"]["psnr"] - img["other_tokens"]["psnr"]
    out["image"] = img
  if c.bev_branch:
    bev = {}
    for name in ("model", "copy", "other_tokens"):
      m_iou, acc, per_class = miou(np.asarray(sums[f"bev/{name}/confusion"]))
      bev[name] = {"miou": m_iou, "pixel_accuracy": acc,
                   "iou_per_class": dict(zip(schema.BEV_CLASSES, per_class))}
    bev["miou_gain"] = bev["model"]["miou"] - bev["copy"]["miou"]
    bev["token_miou_gain"] = bev["model"]["miou"] - bev["other_tokens"]["miou"]
    out["bev"] = bev
  if c.decouple:
    pred = np.concatenate(actions)
    gt = clips.ego_motion[clip, j].astype(np.float32)
    dims = ("dx", "dy", "dyaw")
    mean_gt = gt.mean(0, keepdims=True)
    out["action"] = {
        "model": {"mae": dict(zip(dims, np.abs(pred - gt).mean(0).tolist())),
                  "rmse": dict(zip(dims, np.sqrt(((pred - gt) ** 2).mean(0)).tolist()))},
        "mean_baseline": {"mae": dict(zip(dims, np.abs(mean_gt - gt).mean(0).tolist())),
                          "rmse": dict(zip(dims, np.sqrt(((mean_gt - gt) ** 2).mean(0)).tolist()))},
    }
  toks = np.concatenate(tokens)
  low, _ = c.token_range()
  codes = {}
  if c.decouple:
    parts = {"ego": toks[:, :c.n_ego] - low[0], "env": toks[:, c.n_ego:] - c.m_ego}
  else:
    parts = {"joint": toks}
  for name, ids in parts.items():
    size = c.codebooks[name]
    counts = np.bincount(ids.reshape(-1), minlength=size).astype(np.float64)
    stats = vq_lib.stats_from_counts(jnp.asarray(counts))
    codes[name] = {"size": size, "active": int(stats["active_codes"]),
                   "active_fraction": float(stats["active_codes"]) / size,
                   "perplexity": float(stats["perplexity"])}
  out["codes"] = codes
  return out


# Figures ----------------------------------------------------------------------------------------------
def to_rgb(x: np.ndarray) -> np.ndarray:
  """uint8 image or float [-1, 1] image -> uint8 RGB."""
  if x.dtype == np.uint8:
    return x
  return np.asarray(dt.image_to_uint8(jnp.asarray(x)))


def _bev_rgb(x: np.ndarray) -> np.ndarray:
  return viz_world.bev_to_rgb(np.asarray(x))


def _grid(cells: list[list[tuple[str, np.ndarray]]], path: str, title: str, cell_w: float = 2.2) -> None:
  rows, cols = len(cells), max(len(r) for r in cells)
  fig, axes = plt.subplots(rows, cols, figsize=(cols * cell_w, rows * cell_w * 0.75), squeeze=False)
  for r, row in enumerate(cells):
    for cidx in range(cols):
      ax = axes[r][cidx]
      ax.axis("off")
      if cidx < len(row):
        label, img = row[cidx]
        ax.imshow(img, interpolation="nearest")
        ax.set_title(label, fontsize=7)
  fig.suptitle(title, fontsize=9)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def _pad(x: np.ndarray, size: int) -> np.ndarray:
  """Pad the batch axis to ``size`` by repeating the last row: every figure call then has one shape
  (the eval batch size), so encode and decode compile once for all figures."""
  if len(x) > size:
    raise ValueError(f"figure batch: expected at most {size} rows, got {len(x)}")
  return np.concatenate([x, np.repeat(x[-1:], size - len(x), axis=0)]) if len(x) < size else x


def _encode(tok: dt.Tokenizer, params: Any, obs_t: np.ndarray, obs_t1: np.ndarray, size: int) -> np.ndarray:
  n = len(obs_t)
  return np.asarray(tok.encode(params, _pad(obs_t, size), _pad(obs_t1, size)))[:n]


def decode_batched(tok: dt.Tokenizer, params: Any, obs_t: np.ndarray, bev_t: np.ndarray, tokens: np.ndarray,
                   size: int) -> tuple[np.ndarray | None, np.ndarray | None]:
  """Decode up to ``size`` rows padded to ``size`` (one compiled shape for every figure) -> (future image
  float [-1, 1] [n, H, W, 3] or None, future BEV class map uint8 [n, h, w] or None, per enabled branch)."""
  n = len(obs_t)
  img, bev = tok.decode(params, _pad(obs_t, size), _pad(bev_t, size), _pad(tokens, size))
  img = None if img is None else np.asarray(jnp.clip(img, -1, 1))[:n]
  bev = None if bev is None else np.asarray(jnp.argmax(bev, axis=-1)).astype(np.uint8)[:n]
  return img, bev


def reconstruction_figure(tok: dt.Tokenizer, params: Any, clips: Any, path: str, rows: int,
                          batch_size: int) -> None:
  clip = np.linspace(0, len(clips) - 1, rows).astype(np.int64)
  j = np.ones_like(clip)
  b = clips.pairs(clip, j)
  tokens = _encode(tok, params, b.obs_t, b.obs_t1, batch_size)
  img, bev = decode_batched(tok, params, b.obs_t, b.bev_t, tokens, batch_size)
  cells = []
  for i in range(rows):
    row = [(f"O_t (clip {clip[i]})", b.obs_t[i])]
    if img is not None:
      row += [("decoded O_t+1", to_rgb(img[i])), ("GT O_t+1", b.obs_t1[i])]
    row += [("BEV_t", _bev_rgb(b.bev_t[i]))]
    if bev is not None:
      row += [("decoded BEV_t+1", _bev_rgb(bev[i]))]
    row += [("GT BEV_t+1", _bev_rgb(b.bev_t1[i]))]
    cells.append(row)
  _grid(cells, path, "Dynamics Tokenizer reconstructions (val): current / decoded future / ground truth "
        f"(tokens {tokens[0].tolist()} ...)")


def _transfer_pairs(clips: Any) -> list[tuple[int, int]]:
  """(A, B) clip pairs with contrasting ego motion: fast vs. slow, slow vs. fast, turning vs. straight."""
  m = clips.ego_motion[:, 1]
  fast, slow = int(np.argmax(m[:, 0])), int(np.argmin(m[:, 0]))
  turn = int(np.argmax(np.abs(m[:, 2])))
  straight = int(np.argmin(np.abs(m[:, 2]) + 1e-3 * np.abs(m[:, 0] - np.median(m[:, 0]))))
  pairs = [(fast, slow), (slow, fast), (turn, straight)]
  return [(a, b) if a != b else (a, (b + 1) % len(clips)) for a, b in pairs]


def transfer_figure(tok: dt.Tokenizer, params: Any, clips: Any, path: str, batch_size: int) -> None:
  c = tok.config
  pairs = _transfer_pairs(clips)
  a_idx = np.array([a for a, _ in pairs])
  b_idx = np.array([b for _, b in pairs])
  one = np.ones(len(pairs), np.int64)
  A, B = clips.pairs(a_idx, one), clips.pairs(b_idx, one)
  ta = _encode(tok, params, A.obs_t, A.obs_t1, batch_size)
  tb = _encode(tok, params, B.obs_t, B.obs_t1, batch_size)
  e = c.n_ego
  variants = {
      "B own tokens": tb,
      "B + ego(A)": np.concatenate([ta[:, :e], tb[:, e:]], axis=1),
      "B + env(A)": np.concatenate([tb[:, :e], ta[:, e:]], axis=1),
      "B + both(A)": ta,
  }
  decoded = {k: decode_batched(tok, params, B.obs_t, B.bev_t, v, batch_size) for k, v in variants.items()}
  cells = []
  for i, (a, b) in enumerate(pairs):
    ma, mb = clips.ego_motion[a, 1], clips.ego_motion[b, 1]
    head = [(f"A={a} O_t (dx {ma[0]:.1f} dyaw {ma[2]:.2f})", A.obs_t[i]), ("A GT O_t+1", A.obs_t1[i]),
            (f"B={b} O_t (dx {mb[0]:.1f} dyaw {mb[2]:.2f})", B.obs_t[i])]
    if c.image_branch:
      cells.append(head + [(k, to_rgb(img[i])) for k, (img, _) in decoded.items()])
    if c.bev_branch:
      cells.append([("A BEV_t", _bev_rgb(A.bev_t[i])), ("A GT BEV_t+1", _bev_rgb(A.bev_t1[i])),
                    ("B BEV_t", _bev_rgb(B.bev_t[i]))]
                   + [(k, _bev_rgb(bev[i])) for k, (_, bev) in decoded.items()])
  split = "ego = first %d slots, env = last %d" % (c.n_ego, c.n_env) if c.decouple else \
      "decouple off: 'ego'/'env' are just the first/last slots of one codebook"
  _grid(cells, path, f"Dynamics transfer: tokens of scene A decoded on scene B ({split})")


def _codes_series(workdir: str) -> tuple[dict[str, Any], dict[str, list[tuple[int, int]]]]:
  with open(os.path.join(workdir, "config.json")) as f:
    cfg = json.load(f)
  rows = metrics_lib.read(os.path.join(workdir, metrics_lib.METRICS_FILE))
  series: dict[str, list[tuple[int, int]]] = {}
  for r in rows:
    for k, v in r.items():
      if k.startswith("codes/") and k.endswith("_active"):
        series.setdefault(k[len("codes/"):-len("_active")], []).append((r["step"], v))
  return cfg, series


def find_comparison_runs(workdir: str, explicit: tuple[str, ...] = ()) -> list[str]:
  """Runs to overlay in codes.png: ``explicit`` ones plus sibling workdirs of the same world preset
  whose ``model.decouple`` differs from this run's."""
  runs = [os.path.abspath(d) for d in explicit]
  me = os.path.abspath(workdir)
  try:
    mine, _ = _codes_series(me)
  except FileNotFoundError:
    return runs
  for cfg_path in glob.glob(os.path.join(os.path.dirname(me), "*", "config.json")):
    d = os.path.dirname(os.path.abspath(cfg_path))
    if d == me or d in runs or not os.path.exists(os.path.join(d, metrics_lib.METRICS_FILE)):
      continue
    try:
      other, _ = _codes_series(d)
      same_stage = other.get("name") == mine.get("name")
      same_world = other["data"]["world_preset"] == mine["data"]["world_preset"]
      if same_stage and same_world and other["model"]["decouple"] != mine["model"]["decouple"]:
        runs.append(d)
    except (KeyError, json.JSONDecodeError, FileNotFoundError):
      continue
  return runs


def codes_figure(workdir: str, path: str, compare: tuple[str, ...] = ()) -> list[str]:
  """Active codes per codebook over training for this run and the comparison runs; returns those runs."""
  runs = [os.path.abspath(workdir)] + [d for d in find_comparison_runs(workdir, compare)
                                       if d != os.path.abspath(workdir)]
  fig, ax = plt.subplots(figsize=(6.5, 4))
  for d in runs:
    cfg, series = _codes_series(d)
    tag = "decouple on" if cfg["model"]["decouple"] else "decouple off"
    for name, pts in series.items():
      size = cfg["model"]["m_ego"] + cfg["model"]["m_env"] if name == "joint" else cfg["model"][f"m_{name}"]
      steps, vals = zip(*pts)
      ax.plot(steps, vals, label=f"{os.path.basename(d)} ({tag}): {name} / {size}")
    start = cfg.get("codebook", {}).get("quantize_after", 0)
    if start:  # before it the counts are the lookups of codes nothing trains yet
      ax.axvline(start, color="gray", ls="--", lw=1)
      ax.annotate(f"{os.path.basename(d)}: quantizer on", (start, 0.97), xycoords=("data", "axes fraction"),
                  ha="right", va="top", fontsize=7, color="gray", rotation=90)
  ax.set_xlabel("train step")
  ax.set_ylabel("active codes (used in the log interval)")
  ax.set_title("Codebook usage during training")
  ax.legend(fontsize=7)
  ax.grid(alpha=0.3)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return runs


def losses_figure(workdir: str, path: str) -> None:
  rows = metrics_lib.read(os.path.join(workdir, metrics_lib.METRICS_FILE))
  keys = sorted({k for r in rows for k in r if k.startswith("loss")})
  fig, ax = plt.subplots(figsize=(6.5, 4))
  for k in keys:
    pts = [(r["step"], r[k]) for r in rows if isinstance(r.get(k), (int, float)) and r[k] > 0]
    if pts:
      ax.plot(*zip(*pts), label=k)
  ax.set_yscale("log")
  ax.set_xlabel("train step")
  ax.set_ylabel("loss (unweighted terms)")
  ax.set_title("Dynamics Tokenizer training losses")
  ax.legend(fontsize=7)
  ax.grid(alpha=0.3, which="both")
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def write_figures(tok: dt.Tokenizer, params: Any, clips: Any, workdir: str, config: Any,
                  compare: tuple[str, ...] = ()) -> dict[str, str]:
  fig_dir = os.path.join(workdir, "figures")
  os.makedirs(fig_dir, exist_ok=True)
  paths = {k: os.path.join(fig_dir, f"{k}.png") for k in ("reconstruction", "transfer", "codes", "losses")}
  bs = max(config.eval.batch_size, config.eval.figure_examples, 3)
  rows = min(config.eval.figure_examples, len(clips))
  reconstruction_figure(tok, params, clips, paths["reconstruction"], rows, bs)
  transfer_figure(tok, params, clips, paths["transfer"], bs)
  codes_figure(workdir, paths["codes"], compare)
  losses_figure(workdir, paths["losses"])
  return paths
