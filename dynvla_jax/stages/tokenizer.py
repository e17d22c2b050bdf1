"""Stage 1 of DynVLA: train the Dynamics Tokenizer (paper Section 3.1, Appendix B), evaluate, plot.

``main(config, workdir)`` trains on frame pairs of the procedural world, then evaluates the final
params on the val split and writes ``WORKDIR/summary.json`` and ``WORKDIR/figures/`` (see
``tokenizer_eval``). A rerun on the same workdir resumes from the latest checkpoint.

Training pairs (world schema): image frames (j, j + 1) with the action target ``ego_motion[:, j]`` and
the BEV pair (``bev[:, j - 1]`` -> ``bev[:, j]``), for j in 1 .. F - 2, the frames for which all three
exist (BEV starts at t = image frame 1). Each step draws a batch of clips (epoch-wise permutations of
the train pool) and one random j per clip, both from ``(seed, step)`` only, so a resumed run sees the
same batches. Evaluation uses every (clip, j) pair of the val split.

Loss (Section 3.1):  L = w_mse MSE + w_perc P + w_bev CE + w_vq L_VQ + w_act L_act, with the paper's
weights 1.0 / 1.0 / 0.1 / 1.0 / 1.0. The perceptual term P is picked by ``loss.perceptual_kind``:
1 - SSIM (``"ssim"``, the default) or LPIPS-VGG16 (``"lpips"``, the paper's; ``models.lpips``, Zhang et
al. 2018), which needs a converted weights file (``loss.lpips_weights``). A config that asks for LPIPS
without weights (the ``paper`` preset) falls back to SSIM with one warning line (``resolve_perceptual``);
the explicit ``--perceptual lpips`` flag without weights is an error (``perceptual_from_flags``). The
LPIPS weights ride in the train state's ``extra`` (frozen, a jit argument rather than a constant; they
are checkpointed with it). MSE is taken on images scaled to [-1, 1]; L_act is the squared L2 norm of
the action error after dividing each of (dx, dy, dyaw) by ``model.action_scale``.

Public API for later stages: ``load(workdir) -> (Tokenizer, params)`` restores a trained tokenizer
(validated against its stored config); then ``tokenizer.encode(params, O_t, O_t1)`` gives the tokens.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from tqdm import tqdm

from dynvla_jax.models import dynamics_tokenizer as dt
from dynvla_jax.models import lpips as lpips_lib
from dynvla_jax.models import perceptual
from dynvla_jax.models import vq as vq_lib
from dynvla_jax.train import checkpoints
from dynvla_jax.train import config as config_lib
from dynvla_jax.train import loop
from dynvla_jax.train import metrics as metrics_lib
from dynvla_jax.world import config as wconfig
from dynvla_jax.world import dataset as dataset_lib
from dynvla_jax.world import schema


# Configs --------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class LossConfig:
  """Loss weights (paper Appendix B) and the perceptual term."""

  mse: float = 1.0  # image MSE (on [-1, 1] images)
  perceptual: float = 1.0  # image perceptual term (paper: LPIPS)
  # "ssim" (1 - SSIM), "lpips" (LPIPS-VGG16, needs lpips_weights) or "none"; see models.perceptual.
  perceptual_kind: str = "ssim"
  lpips_weights: str = ""  # LPIPS weights file (.npz written by experiments.convert_lpips)
  bev: float = 0.1  # BEV cross-entropy (lambda_bev)
  vq: float = 1.0  # VQ loss (lambda_vq)
  act: float = 1.0  # action regularization (lambda_act-reg)

  def __post_init__(self):
    for f in ("mse", "perceptual", "bev", "vq", "act"):
      if getattr(self, f) < 0:
        raise ValueError(f"LossConfig.{f}: expected a weight >= 0, got {getattr(self, f)!r}")
    kinds = perceptual.names() + perceptual.WEIGHTED
    if self.perceptual_kind not in kinds:
      raise ValueError(f"LossConfig.perceptual_kind: expected one of {kinds}, got {self.perceptual_kind!r}")


@dataclasses.dataclass(frozen=True)
class CodebookConfig:
  """Codebook bookkeeping during training; the dead-code restart is off by default (see models.vq)."""

  # "data": codes start as encoder outputs of one init batch (k-means-style data init, as SoundStream and
  # EnCodec do); "random": N(0, codebook_init_std). At initialisation the encoder's query outputs barely
  # depend on the input, so randomly placed codes are mostly far from all of them: a few codes win every
  # lookup and the rest never receive a gradient (collapse within ~100 steps here).
  init: str = "data"
  init_pairs: int = 64  # frame pairs encoded for the data init (>= M / N tokens per codebook)
  usage_decay: float = 0.99  # EMA decay of per-code usage (kept in the train state)
  restart: bool = False  # re-seed codes whose usage EMA < restart_threshold / M
  restart_every: int = 200  # steps between restart checks
  restart_threshold: float = 0.01  # fraction of uniform usage under which a code counts as dead
  # The codebooks the restart may re-seed (() = every one): e.g. ("env",) leaves the ego codes, whose
  # layout the action term shapes, as they are.
  restart_books: tuple[str, ...] = ()
  # Steps of a quantizer-free warm-up (0 = quantize from the first step, as the paper). For the first
  # quantize_after steps the decoders and the action head read the continuous e_t and there is no VQ
  # loss; after step quantize_after the codebooks are re-initialised from that step's encoder outputs
  # (as ``init="data"``) and training goes on with the quantizer. The codes then start where an encoder
  # that already separates the motions puts its outputs, instead of around the input-independent
  # outputs of an untrained one.
  quantize_after: int = 0

  def __post_init__(self):
    if not 0.0 <= self.usage_decay < 1.0:
      raise ValueError(f"CodebookConfig.usage_decay: expected a float in [0, 1), got {self.usage_decay!r}")
    if self.init not in ("data", "random"):
      raise ValueError(f"CodebookConfig.init: expected 'data' or 'random', got {self.init!r}")
    if self.init_pairs < 1:
      raise ValueError(f"CodebookConfig.init_pairs: expected an int >= 1, got {self.init_pairs!r}")
    if self.restart_every < 1:
      raise ValueError(f"CodebookConfig.restart_every: expected an int >= 1, got {self.restart_every!r}")
    if self.quantize_after < 0:
      raise ValueError(f"CodebookConfig.quantize_after: expected an int >= 0, got {self.quantize_after!r}")


@dataclasses.dataclass(frozen=True)
class DataConfig:
  """Where frame pairs come from."""

  source: str = "world"  # "world" (dynvla_jax.world.dataset) or "synthetic" (shifted noise, for dev)
  world_preset: str = "small"  # dynvla_jax.world.config preset
  train_pool: int = 0  # train clips generated once and cached (0: the world's num_train)
  val_size: int = 0  # val clips evaluated (0: the world's num_val)
  cache_dir: str = ""  # where the tokenizer's clips (3 fields only) are cached ("" = WORKDIR/data)
  world_cache_dir: str = ""  # read / fill the world's own shard cache here (shared with other stages)

  def __post_init__(self):
    if self.source not in ("world", "synthetic"):
      raise ValueError(f"DataConfig.source: expected 'world' or 'synthetic', got {self.source!r}")
    if self.world_preset not in wconfig.PRESETS:
      raise ValueError(f"DataConfig.world_preset: expected one of {wconfig.PRESETS}, "
                       f"got {self.world_preset!r}")
    if self.train_pool < 0 or self.val_size < 0:
      raise ValueError(f"DataConfig.train_pool/val_size: expected ints >= 0, got "
                       f"{(self.train_pool, self.val_size)}")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
  """Evaluation on the val split and figures."""

  batch_size: int = 64  # pairs per eval batch
  max_pairs: int = 0  # evaluate at most this many (clip, j) pairs (0: all)
  figure_examples: int = 6  # rows of the reconstruction grid

  def __post_init__(self):
    if self.batch_size < 1 or self.max_pairs < 0 or self.figure_examples < 1:
      raise ValueError(f"EvalConfig: expected batch_size >= 1, max_pairs >= 0, figure_examples >= 1, got "
                       f"{(self.batch_size, self.max_pairs, self.figure_examples)}")


@dataclasses.dataclass(frozen=True)
class TokenizerStageConfig:
  """Everything stage 1 reads. ``model.image_size`` / ``bev_size`` must match the world preset."""

  name: str = "tokenizer"  # stage name (recorded in the checkpoint assets)
  model: dt.TokenizerConfig = dt.TokenizerConfig()
  loss: LossConfig = LossConfig()
  codebook: CodebookConfig = CodebookConfig()
  data: DataConfig = DataConfig()
  optim: config_lib.OptimConfig = config_lib.OptimConfig()
  loop: config_lib.LoopConfig = config_lib.LoopConfig()
  eval: EvalConfig = EvalConfig()

  def __post_init__(self):
    w = self.world_config()
    want = ((w.image_height, w.image_width), (w.bev_height, w.bev_width), schema.NUM_BEV_CLASSES)
    got = (self.model.image_size, self.model.bev_size, self.model.num_bev_classes)
    if want != got:
      raise ValueError(f"TokenizerStageConfig.model: expected (image_size, bev_size, num_bev_classes) = "
                       f"{want} of world preset {self.data.world_preset!r}, got {got}")
    if self.codebook.quantize_after >= self.loop.steps:
      raise ValueError(f"TokenizerStageConfig.codebook.quantize_after: expected an int < loop.steps = "
                       f"{self.loop.steps} (the quantizer-free warm-up must end before the run does; 0 "
                       f"quantizes from the first step), got {self.codebook.quantize_after}")
    if self.codebook.restart and self.model.quantizer == "fsq":
      raise ValueError("TokenizerStageConfig.codebook.restart: expected False with model.quantizer='fsq' "
                       "(FSQ codes are a fixed grid: there are no learned codes to re-seed), got True")
    if self.codebook.restart and self.model.vq_linear:
      # A restart writes encoder outputs into the codes; with SimVQ codes (basis x map) it would write
      # them into the frozen basis, where they would not be the codes.
      raise ValueError("TokenizerStageConfig.codebook.restart: expected False with model.vq_linear=True "
                       "(SimVQ codes are a frozen basis times a learned map), got True")

    names = tuple(self.model.codebooks)
    if not set(self.codebook.restart_books) <= set(names):
      raise ValueError(f"TokenizerStageConfig.codebook.restart_books: expected names among the model's "
                       f"codebooks {names} (() = all), got {self.codebook.restart_books}")

  def world_config(self) -> wconfig.WorldConfig:
    return wconfig.get_world_config(self.data.world_preset)


def _model_for_world(world_preset: str, **kw: Any) -> dt.TokenizerConfig:
  w = wconfig.get_world_config(world_preset)
  return dt.TokenizerConfig(image_size=(w.image_height, w.image_width), bev_size=(w.bev_height, w.bev_width),
                            num_bev_classes=schema.NUM_BEV_CLASSES, **kw)


def _tiny() -> TokenizerStageConfig:
  """Tests and smoke runs: seconds on CPU."""
  return TokenizerStageConfig(
      model=_model_for_world("tiny", patch_size=8, bev_patch_size=8, **dt.VARIANTS["mu"], action_hidden=64),
      data=DataConfig(world_preset="tiny", train_pool=64, val_size=16),
      optim=config_lib.OptimConfig(peak_lr=1e-3, warmup_steps=5),
      loop=config_lib.LoopConfig(steps=20, batch_size=8, log_every=5, ckpt_every=10),
      eval=EvalConfig(batch_size=32, figure_examples=4))


def _small() -> TokenizerStageConfig:
  """The CPU demo: world generation + train + eval in about 10 minutes on 2 cores."""
  # Encoder and BEV decoder on 16-pixel patches (4 x 8 image, 4 x 4 BEV patches: the dynamics are
  # coarse), image decoder on 8-pixel patches (its head re-draws P x P pixels from one 192-wide token,
  # and at P = 16 it cannot re-draw shifted texture: +0.8 dB over copy vs. +1.2 dB at P = 8 in equal
  # steps here). Batch 16: more updates for the same compute beat batch 32 in a fixed budget.
  # Half the steps without the quantizer (codebook.quantize_after): with the paper's quantize-from-step-0
  # the codebooks collapse to 27 / 64 ego and 10 / 64 env codes at this budget and the ego tokens hold
  # little of the motion (action dx RMSE 2.90 m vs 3.41 for the mean); after the warm-up 57 / 64 and
  # 33 / 64 codes stay in use and dx RMSE is 2.42 m (the unquantized encoder's bound: 2.28). README,
  # "Where the dynamics are lost". ``codebook.quantize_after=0`` is the paper's recipe.
  return TokenizerStageConfig(
      model=_model_for_world("small", patch_size=16, dec_patch_size=8, bev_patch_size=16, **dt.VARIANTS["S"]),
      data=DataConfig(world_preset="small", train_pool=1024, val_size=256),
      codebook=CodebookConfig(quantize_after=800),
      optim=config_lib.OptimConfig(peak_lr=1e-3, warmup_steps=100),
      loop=config_lib.LoopConfig(steps=1600, batch_size=16, log_every=50, ckpt_every=400))


def _base() -> TokenizerStageConfig:
  """One GPU."""
  return TokenizerStageConfig(
      model=_model_for_world("base", patch_size=16, bev_patch_size=16, **dt.VARIANTS["B"], dtype="bfloat16"),
      data=DataConfig(world_preset="base"),
      optim=config_lib.OptimConfig(peak_lr=3e-4, warmup_steps=1000),
      loop=config_lib.LoopConfig(steps=50_000, batch_size=64, log_every=100, ckpt_every=5000))


def _paper() -> TokenizerStageConfig:
  """Appendix B exactly: hidden 1024, L_Enc 12, L_Dec 8, batch 32, 200k steps, peak lr 1e-4, 1k warm-up.

  The perceptual term is the paper's LPIPS; without ``loss.lpips_weights`` it falls back to SSIM.
  """
  return TokenizerStageConfig(
      model=_model_for_world("paper", patch_size=16, bev_patch_size=16, **dt.VARIANTS["paper"],
                             dtype="bfloat16", remat=True),
      loss=LossConfig(perceptual_kind="lpips"),
      data=DataConfig(world_preset="paper"),
      optim=config_lib.OptimConfig(peak_lr=1e-4, warmup_steps=1000, b1=0.9, b2=0.95),
      loop=config_lib.LoopConfig(steps=200_000, batch_size=32, log_every=100, ckpt_every=5000))


PRESETS = config_lib.Presets("tokenizer")
PRESETS.register("tiny", _tiny)
PRESETS.register("small", _small)
PRESETS.register("base", _base)
PRESETS.register("paper", _paper)
PRESETS.register("debug", _tiny)  # the house "debug" variant of every stage


def get_config(preset: str, **overrides: Any) -> TokenizerStageConfig:
  return PRESETS.get(preset, **overrides)


def _with_loss(cfg: TokenizerStageConfig, **fields: Any) -> TokenizerStageConfig:
  return dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, **fields))


def perceptual_from_flags(cfg: TokenizerStageConfig, kind: str | None, weights: str | None
                          ) -> TokenizerStageConfig:
  """``cfg`` with the CLI's ``--perceptual KIND`` / ``--lpips-weights W`` applied.

  ``--lpips-weights`` alone selects LPIPS (SSIM is the default only without weights). An explicit
  ``--perceptual lpips`` with no weights file (neither the flag nor ``loss.lpips_weights``) raises
  ValueError saying how to get one; so does ``--lpips-weights`` beside another ``--perceptual``.
  """
  if kind is None and weights:
    kind = "lpips"
  if weights and kind != "lpips":
    raise ValueError(f"--lpips-weights is only read with --perceptual lpips, got --perceptual {kind}")
  if kind is None:
    return cfg
  if kind == "lpips" and not (weights or cfg.loss.lpips_weights):
    raise ValueError(f"--perceptual lpips needs --lpips-weights W. {lpips_lib.HOW_TO_GET}")
  return _with_loss(cfg, perceptual_kind=kind, **({"lpips_weights": weights} if weights else {}))


def resolve_perceptual(cfg: TokenizerStageConfig, warn: Any = None) -> TokenizerStageConfig:
  """The config that runs: LPIPS asked for by the config without a weights file becomes SSIM.

  Prints one warning line (to stderr, or through ``warn(line)``) when it falls back; the returned
  config (the one saved to ``config.json``) then says ``ssim``.
  """
  if cfg.loss.perceptual_kind != "lpips" or cfg.loss.lpips_weights:
    return cfg
  line = ("warning: loss.perceptual_kind='lpips' but no loss.lpips_weights file: using the default "
          "perceptual term 'ssim' instead (convert weights with experiments.convert_lpips and pass "
          "--lpips-weights W)")
  (warn or (lambda m: print(m, file=sys.stderr, flush=True)))(line)
  return _with_loss(cfg, perceptual_kind="ssim")


# Data -----------------------------------------------------------------------------------------------
@struct.dataclass
class TokenizerBatch:
  """One batch of frame-pair triples (numpy on the host, jax on device)."""

  obs_t: Any  # uint8 [B, H, W, 3]    O_t
  obs_t1: Any  # uint8 [B, H, W, 3]   O_{t+1}
  bev_t: Any  # uint8 [B, Hb, Wb]     BEV_t
  bev_t1: Any  # uint8 [B, Hb, Wb]    BEV_{t+1}
  action: Any  # float32 [B, 3]       ego motion (dx, dy, dyaw) from t to t+1


def check_batch(batch: TokenizerBatch, model: dt.TokenizerConfig) -> None:
  """ValueError(expected, got) for wrong shapes, dtypes or value ranges."""
  for name in ("obs_t", "obs_t1"):
    x = getattr(batch, name)
    dt.check_images(x, name, model.image_size)
    if np.dtype(x.dtype) != np.uint8:
      raise ValueError(f"{name}: expected dtype uint8, got {np.dtype(x.dtype)}")
  for name in ("bev_t", "bev_t1"):
    dt.check_bev(getattr(batch, name), name, model.bev_size, model.num_bev_classes)
  b = batch.obs_t.shape[0]
  a = batch.action
  if tuple(a.shape) != (b, 3) or not np.issubdtype(np.dtype(a.dtype), np.floating):
    raise ValueError(f"action: expected float [{b}, 3], got {np.dtype(a.dtype)} {list(a.shape)}")
  for name in ("obs_t1", "bev_t", "bev_t1"):
    if getattr(batch, name).shape[0] != b:
      raise ValueError(f"{name}: expected batch size {b}, got {getattr(batch, name).shape[0]}")


@dataclasses.dataclass
class Clips:
  """World clips on the host: everything the tokenizer reads from a split."""

  images: np.ndarray  # uint8 [N, F, H, W, 3]   O_{t-1} .. O_{t+k_max}
  bev: np.ndarray  # uint8 [N, G, Hb, Wb]       BEV_t .. BEV_{t+k_max}, G = F - 1
  ego_motion: np.ndarray  # float32 [N, F-1, 3]  ego_motion[:, j]: image frame j -> j + 1

  def __post_init__(self):
    n, f = self.images.shape[:2]
    if self.images.dtype != np.uint8 or self.images.ndim != 5 or self.images.shape[-1] != 3:
      raise ValueError(f"Clips.images: expected uint8 [N, F, H, W, 3], got {self.images.dtype} "
                       f"{list(self.images.shape)}")
    if f < 3:
      raise ValueError(f"Clips.images: expected F >= 3 frames (k_max >= 1), got {f}")
    if self.bev.shape[:2] != (n, f - 1) or self.bev.ndim != 4:
      raise ValueError(f"Clips.bev: expected [{n}, {f - 1}, Hb, Wb], got {list(self.bev.shape)}")
    if self.ego_motion.shape != (n, f - 1, 3):
      raise ValueError(f"Clips.ego_motion: expected [{n}, {f - 1}, 3], got {list(self.ego_motion.shape)}")

  def __len__(self) -> int:
    return self.images.shape[0]

  @property
  def pair_offsets(self) -> np.ndarray:
    """Valid j (first image frame of a pair): 1 .. F - 2."""
    return np.arange(1, self.images.shape[1] - 1)

  def pairs(self, clip: np.ndarray, j: np.ndarray) -> TokenizerBatch:
    """The (clip[i], j[i]) triples as a host batch."""
    return TokenizerBatch(obs_t=self.images[clip, j], obs_t1=self.images[clip, j + 1],
                          bev_t=self.bev[clip, j - 1], bev_t1=self.bev[clip, j],
                          action=self.ego_motion[clip, j].astype(np.float32))

  def train_batch(self, step: int, batch_size: int, seed: int, rows: slice = slice(None)) -> TokenizerBatch:
    """Batch of train step ``step``: clips from per-epoch permutations, one random j per clip.

    ``rows``: build only these rows of it (one host's share in a multi-host run).
    """
    n = len(self)
    pos = step * batch_size + np.arange(batch_size)
    epochs = pos // n
    clip = np.empty(batch_size, np.int64)
    for e in np.unique(epochs):
      perm = np.random.default_rng((seed, 1, int(e))).permutation(n)
      clip[epochs == e] = perm[pos[epochs == e] % n]
    offs = self.pair_offsets
    j = offs[np.random.default_rng((seed, 2, step)).integers(0, len(offs), batch_size)]
    return self.pairs(clip[rows], j[rows])

  def all_pairs(self, max_pairs: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(clip, j) of every pair, clip-major; the first ``max_pairs`` if given."""
    offs = self.pair_offsets
    clip = np.repeat(np.arange(len(self)), len(offs))
    j = np.tile(offs, len(self))
    if max_pairs:
      clip, j = clip[:max_pairs], j[:max_pairs]
    return clip, j


def synthetic_clips(w: wconfig.WorldConfig, size: int, seed: int) -> Clips:
  """Dev data until/without the world: smooth noise scrolled sideways by the 'ego' each frame.

  Frame j + 1 is frame j shifted by round(dy) columns, and the BEV shifts likewise, so the pairs carry
  a learnable dynamics signal; ``ego_motion`` holds the shifts.
  """
  rs = np.random.default_rng(seed)
  f = w.num_images
  h, wd, hb, wb = w.image_height, w.image_width, w.bev_height, w.bev_width
  base = rs.integers(0, 256, (size, h // 4, (wd + 8 * f) // 4, 3)).astype(np.uint8)
  base = base.repeat(4, axis=1).repeat(4, axis=2)
  bev_base = rs.integers(0, schema.NUM_BEV_CLASSES, (size, hb // 4, (wb + 8 * f) // 4)).astype(np.uint8)
  bev_base = bev_base.repeat(4, axis=1).repeat(4, axis=2)
  shifts = rs.integers(-3, 4, (size, f - 1))
  offset = np.concatenate([np.zeros((size, 1), np.int64), np.cumsum(shifts, axis=1)], axis=1) + 4 * f
  images = np.stack([np.stack([base[i, :, o:o + wd] for o in offset[i]]) for i in range(size)])
  bev = np.stack([np.stack([bev_base[i, :, o:o + wb] for o in offset[i, 1:]]) for i in range(size)])
  ego = np.zeros((size, f - 1, 3), np.float32)
  ego[..., 1] = shifts
  return Clips(images=images, bev=bev, ego_motion=ego)


def _world_clips(w: wconfig.WorldConfig, split: str, size: int, world_cache_dir: str = "") -> Clips:
  from dynvla_jax.world import dataset

  ds = dataset.WorldDataset(w, world_cache_dir or None)
  if size > ds.size(split) and split != "train":
    raise ValueError(f"data: expected at most {ds.size(split)} {split} clips, got {size}")
  chunk = w.gen_batch * 4
  parts = []
  for start in tqdm(range(0, size, chunk), desc=f"world {split} clips", leave=False):
    s = ds.batch(split, start, min(chunk, size - start))
    parts.append((np.asarray(s.images), np.asarray(s.bev), np.asarray(s.ego_motion, np.float32)))
  return Clips(*(np.concatenate(p) for p in zip(*parts)))


def load_clips(cfg: TokenizerStageConfig, split: str, size: int, cache_dir: str) -> Clips:
  """Generate (or read from the cache) the first ``size`` clips of ``split``."""
  w = cfg.world_config()
  path = dataset_lib.cache_file(cache_dir, cfg.data.source, split, size,
                                {"world": dataset_lib.world_identity(w), "source": cfg.data.source})
  if os.path.exists(path):
    with np.load(path) as z:
      return Clips(images=z["images"], bev=z["bev"], ego_motion=z["ego_motion"])
  if cfg.data.source == "synthetic":
    clips = synthetic_clips(w, size, seed=w.seed + wconfig.SPLITS.index(split) * 1000)
  else:
    clips = _world_clips(w, split, size, cfg.data.world_cache_dir)
  os.makedirs(cache_dir, exist_ok=True)
  tmp = path + ".tmp.npz"
  np.savez(tmp, images=clips.images, bev=clips.bev, ego_motion=clips.ego_motion)
  os.replace(tmp, path)
  return clips


# Loss and task --------------------------------------------------------------------------------------
def cross_entropy(logits: jax.Array, labels: jax.Array) -> jax.Array:
  """Softmax cross-entropy [...] of logits [..., C] and integer labels [...].

  Written with a one-hot product instead of ``optax.softmax_cross_entropy_with_integer_labels``: the
  latter's ``take_along_axis`` builds iota index arrays whose backward scatter XLA:CPU spends many
  seconds constant-folding at compile time (and runs slower than a fused multiply-add).
  """
  logits = logits.astype(jnp.float32)
  onehot = jax.nn.one_hot(labels, logits.shape[-1], dtype=jnp.float32)
  return jax.nn.logsumexp(logits, axis=-1) - jnp.sum(logits * onehot, axis=-1)


def compute_losses(cfg: TokenizerStageConfig, out: dict[str, jax.Array], aux: dict[str, Any],
                   batch: TokenizerBatch, perceptual_fn: perceptual.PerceptualFn | None = None
                   ) -> tuple[jax.Array, dict[str, jax.Array]]:
  """Total loss and its (unweighted) terms ``loss/<term>``.

  ``perceptual_fn(pred, target) -> [B]`` (images in [0, 1]) replaces the registered loss named by
  ``loss.perceptual_kind``; the weighted kinds (LPIPS) come in this way, bound to their weights.
  """
  m, w = cfg.model, cfg.loss
  terms: dict[str, jax.Array] = {}
  total = jnp.zeros((), jnp.float32)
  if m.image_branch:
    target = dt.image_to_float(batch.obs_t1)
    pred = out["image"]
    terms["loss/mse"] = jnp.mean((pred - target) ** 2)
    if w.perceptual_kind != "none":
      fn = perceptual_fn or perceptual.get(w.perceptual_kind)
      terms["loss/perceptual"] = jnp.mean(fn((pred + 1) / 2, (target + 1) / 2))
      total += w.perceptual * terms["loss/perceptual"]
    total += w.mse * terms["loss/mse"]
  if m.bev_branch:
    terms["loss/bev_ce"] = jnp.mean(cross_entropy(out["bev_logits"], batch.bev_t1))
    total += w.bev * terms["loss/bev_ce"]
  terms["loss/vq"] = aux["vq_loss"]
  total += w.vq * terms["loss/vq"]
  if m.decouple:
    scale = jnp.asarray(m.action_scale, jnp.float32)
    err = (out["action"] - batch.action.astype(jnp.float32)) / scale
    terms["loss/act"] = jnp.mean(jnp.sum(err**2, axis=-1))
    total += w.act * terms["loss/act"]
  return total, terms


def _codes_from(pool: jax.Array, size: int, rng: jax.Array) -> jax.Array:
  """``size`` distinct rows of ``pool`` [P, V] (with replacement if P < size) plus 1% of its spread as noise."""
  k_pick, k_noise = jax.random.split(rng)
  if pool.shape[0] >= size:
    pick = jax.random.permutation(k_pick, pool.shape[0])[:size]
  else:
    pick = jax.random.randint(k_pick, (size,), 0, pool.shape[0])
  spread = jnp.std(pool, axis=0, keepdims=True)
  return pool[pick] + 0.01 * spread * jax.random.normal(k_noise, (size, pool.shape[1]))


def _set_codebooks(model_cfg: dt.TokenizerConfig, params: Any, pools: dict[str, jax.Array],
                   rng: jax.Array) -> Any:
  """Every codebook set from its pool of encoder outputs {name: [P, V]}; FSQ params are returned as they are."""
  if model_cfg.quantizer == "fsq":
    return params
  params = dict(params)
  for i, (name, size) in enumerate(model_cfg.codebooks.items()):
    key = f"vq_{name}"
    codes = _codes_from(pools[name].reshape(-1, model_cfg.d_vq), size, jax.random.fold_in(rng, i))
    params[key] = {**params[key], "codebook": codes.astype(params[key]["codebook"].dtype)}
  return params


def _pools(model_cfg: dt.TokenizerConfig, e: jax.Array) -> dict[str, jax.Array]:
  """Continuous dynamics e [B, N, V] -> {codebook name: its slots' vectors [B * N_slots, V]}."""
  n_ego = model_cfg.n_ego
  pools = {"ego": e[:, :n_ego], "env": e[:, n_ego:]} if model_cfg.decouple else {"joint": e}
  return {k: v.reshape(-1, v.shape[-1]) for k, v in pools.items()}


def data_init_codebooks(model_cfg: dt.TokenizerConfig, params: Any, batch: TokenizerBatch,
                        rng: jax.Array) -> Any:
  """Codebooks set to distinct encoder outputs of ``batch`` (plus 1% noise), one draw per codebook.

  FSQ has no learned codes (a fixed grid): its params are returned unchanged.
  """
  if model_cfg.quantizer == "fsq":
    return params
  e = dt.DynamicsTokenizer(model_cfg).apply({"params": params}, batch.obs_t, batch.obs_t1,
                                           method=dt.DynamicsTokenizer.encode_continuous)
  return _set_codebooks(model_cfg, params, _pools(model_cfg, e), rng)


def make_task(cfg: TokenizerStageConfig, train: Clips, lpips_params: Any = None) -> loop.Task:
  """The tokenizer as a ``loop.Task``: init, loss, batches, codebook bookkeeping, metrics.

  With ``loss.perceptual_kind == "lpips"`` the LPIPS weights are ``lpips_params`` or else read from
  ``loss.lpips_weights`` (ValueError / FileNotFoundError saying how to get them); they enter the train
  state's ``extra["lpips"]`` through ``init``'s inputs (``Task.init_batch``).
  """
  if cfg.loss.perceptual_kind == "lpips" and lpips_params is None:
    lpips_params = lpips_lib.load(cfg.loss.lpips_weights)
  if cfg.loss.perceptual_kind != "lpips":
    lpips_params = None
  model = dt.DynamicsTokenizer(cfg.model)
  tok = dt.Tokenizer(cfg.model)
  books = cfg.model.codebooks
  warmup = cfg.codebook.quantize_after > 0

  def uniform_usage():
    return {name: jnp.full((size,), 1.0 / size, jnp.float32) for name, size in books.items()}
  check_batch(train.pairs(np.arange(min(2, len(train))), train.pair_offsets[:1].repeat(min(2, len(train)))),
              cfg.model)

  def init(rng, inputs=None):
    # inputs: {"codes": a batch for the codebooks' data init, "lpips": LPIPS weights}, each optional.
    inputs = inputs or {}
    k_model, k_codes = jax.random.split(rng)
    params = model.init(k_model, *tok.dummy_inputs())["params"]
    if "codes" in inputs:
      params = data_init_codebooks(cfg.model, params, inputs["codes"], k_codes)
    extra = {"usage": uniform_usage()}
    if warmup:
      extra["quantize"] = jnp.zeros((), bool)  # set by post_update after codebook.quantize_after steps
    if "lpips" in inputs:
      extra["lpips"] = inputs["lpips"]  # frozen: no gradient reaches extra, and the loss passes it on
    return params, extra

  def loss_fn(params, extra, batch, rng):
    del rng  # the tokenizer is deterministic (no dropout)
    quantize = extra["quantize"] if warmup else True
    out, aux = model.apply({"params": params}, batch.obs_t, batch.obs_t1, batch.bev_t, quantize)
    perceptual_fn = None
    kept = {"quantize": extra["quantize"]} if warmup else {}
    if lpips_params is not None:
      if "lpips" not in extra:
        raise ValueError("tokenizer task: loss.perceptual_kind='lpips' needs the LPIPS weights in the train "
                         "state: initialise with task.init(rng, task.init_batch())")
      kept["lpips"] = extra["lpips"]
      perceptual_fn = functools.partial(lpips_lib.lpips, extra["lpips"])
    total, terms = compute_losses(cfg, out, aux, batch, perceptual_fn)
    metrics = dict(terms)
    usage = {}
    for name, a in aux["vq"].items():
      metrics[f"vq/{name}/counts"] = a["counts"]
      metrics[f"vq/{name}/batch_perplexity"] = a["perplexity"]
      usage[name] = vq_lib.update_usage_ema(extra["usage"][name], a["counts"], cfg.codebook.usage_decay)
    return total, {"metrics": metrics, "extra": {"usage": usage, **kept},
                   "vq_inputs": _pools(cfg.model, aux["e"])}

  def start_quantizing(state, aux, rng):
    # After quantize_after steps: codes from this step's encoder outputs, usage reset, quantizer on.
    def switch(state):
      params = _set_codebooks(cfg.model, state.params, jax.lax.stop_gradient(aux["vq_inputs"]), rng)
      return state.replace(params=params, extra={**state.extra, "usage": uniform_usage(),
                                                 "quantize": jnp.ones((), bool)})

    return jax.lax.cond(state.step == cfg.codebook.quantize_after, switch, lambda s: s, state)

  def restart_dead(state, aux, rng):
    def restart(params_usage):
      params, usage = params_usage
      usage, n_restarted = dict(usage), {}
      for i, name in enumerate(books):
        if cfg.codebook.restart_books and name not in cfg.codebook.restart_books:
          n_restarted[name] = jnp.zeros((), jnp.int32)
          continue
        key = f"vq_{name}"
        book, u, n = vq_lib.restart_dead_codes(params[key]["codebook"], usage[name],
                                               jax.lax.stop_gradient(aux["vq_inputs"][name]),
                                               jax.random.fold_in(rng, i), cfg.codebook.restart_threshold)
        params = {**params, key: {**params[key], "codebook": book}}
        usage[name], n_restarted[name] = u, n
      return (params, usage), n_restarted

    def keep(params_usage):
      return params_usage, {name: jnp.zeros((), jnp.int32) for name in books}

    due = state.step % cfg.codebook.restart_every == 0
    if warmup:
      due = due & state.extra["quantize"]
    (params, usage), n = jax.lax.cond(due, restart, keep, (state.params, state.extra["usage"]))
    state = state.replace(params=params, extra={**state.extra, "usage": usage})
    return state, {f"vq/{name}/restarted": v for name, v in n.items()}

  post_update = None
  if warmup or cfg.codebook.restart:
    def post_update(state, aux, rng):
      metrics = {}
      if warmup:
        state = start_quantizing(state, aux, jax.random.fold_in(rng, 1))
      if cfg.codebook.restart:
        state, metrics = restart_dead(state, aux, rng)
      return state, metrics

  def summarize(row: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in row.items():
      if k.endswith("/counts"):
        name = k.split("/")[1]
        stats = vq_lib.stats_from_counts(jnp.asarray(v))
        out[f"codes/{name}_active"] = int(stats["active_codes"])
        out[f"codes/{name}_perplexity"] = float(stats["perplexity"])
      elif k.endswith("/restarted"):
        out[k] = float(v)  # mean per step over the interval; the sum is the interval count
      else:
        out[k] = v
    return out

  loss_terms = tuple(f"loss/{t}" for t in ("mse", "perceptual", "bev_ce", "vq", "act"))
  progress = ("loss",) + loss_terms + tuple(f"codes/{name}_active" for name in books)
  assets = {"stage": cfg.name, "tokenizer_config": config_lib.to_dict(cfg.model),
            "stage_config": config_lib.to_dict(cfg)}
  def init_batch():
    inputs = {}
    if cfg.codebook.init == "data":  # a draw of its own (seed offset), not the first train batch
      inputs["codes"] = train.train_batch(0, cfg.codebook.init_pairs, cfg.loop.seed + 7919)
    if lpips_params is not None:
      inputs["lpips"] = lpips_params
    return inputs

  needs_inputs = cfg.codebook.init == "data" or lpips_params is not None
  return loop.Task(init=init, init_batch=init_batch if needs_inputs else None, loss=loss_fn,
                   batch=lambda step: train.train_batch(step, cfg.loop.batch_size, cfg.loop.seed),
                   local_batch=lambda step, rows: train.train_batch(step, cfg.loop.batch_size, cfg.loop.seed,
                                                                    rows),
                   post_update=post_update, summarize=summarize, loss_terms=loss_terms,
                   progress_keys=progress, assets=assets)


# Loading a trained tokenizer ------------------------------------------------------------------------
def load(workdir: str, step: int | None = None) -> tuple[dt.Tokenizer, Any]:
  """A trained tokenizer and its params from a stage-1 workdir (latest checkpoint by default).

  The model config comes from the checkpoint's assets; the params are validated against it (tree,
  shapes, dtypes) before use, so a mismatched or partial checkpoint raises ValueError.
  """
  assets, step = checkpoints.load_assets(workdir, step)
  model_cfg = config_lib.from_dict(dt.TokenizerConfig, assets["tokenizer_config"])
  tok = dt.Tokenizer(model_cfg)
  expected = jax.eval_shape(tok.init, jax.random.key(0))
  params, _, _ = checkpoints.load_params(workdir, expected=expected, step=step)
  return tok, params


# Stage entry point ----------------------------------------------------------------------------------
OUTPUTS = ("summary.json", "figures")


def main(config: TokenizerStageConfig, workdir: str, *, overwrite: bool = False,
         compare: tuple[str, ...] = (), mesh: Any = None) -> dict[str, Any]:
  """Train (or resume) in ``workdir``, evaluate on val, write summary.json and figures; return the summary.

  ``mesh``: the training device mesh (``train.sharding.make_mesh``; default every device on data).
  """
  from dynvla_jax.stages import tokenizer_eval  # matplotlib is only needed here

  t_start = time.perf_counter()
  config = resolve_perceptual(config)  # LPIPS without weights -> SSIM, one warning line
  # Read the LPIPS weights before the (slow) data: a bad file fails at once.
  lpips_params = lpips_lib.load(config.loss.lpips_weights) if config.loss.perceptual_kind == "lpips" else None
  loop.prepare_workdir(workdir, config, overwrite=overwrite, outputs=OUTPUTS)
  w = config.world_config()
  cache = config.data.cache_dir or os.path.join(workdir, "data")
  train = load_clips(config, "train", config.data.train_pool or w.num_train, cache)
  val = load_clips(config, "val", config.data.val_size or w.num_val, cache)
  t_data = time.perf_counter() - t_start

  result = loop.train(make_task(config, train, lpips_params), config.optim, config.loop, workdir, mesh=mesh)
  t_train = time.perf_counter() - t_start - t_data

  tok, params = load(workdir)
  summary = tokenizer_eval.evaluate(tok, params, val, config.eval)
  rows = metrics_lib.read(os.path.join(workdir, metrics_lib.METRICS_FILE))  # the whole run, all reruns
  rates = [r["steps_per_sec"] for r in rows if isinstance(r.get("steps_per_sec"), (int, float))
           and np.isfinite(r["steps_per_sec"])]
  summary["training"] = {
      "steps": config.loop.steps, "resumed_from": result.start_step, "num_traces": result.num_traces,
      "first_step_seconds": result.first_step_seconds, "perceptual": config.loss.perceptual_kind,
      "steps_per_sec": float(np.median(rates)) if rates else None,
      "final_loss": rows[-1]["loss"] if rows else None,
      "data_seconds": t_data, "train_seconds": t_train, "train_clips": len(train), "val_clips": len(val),
  }
  tokenizer_eval.write_figures(tok, params, val, workdir, config, compare=compare)
  summary["training"]["total_seconds"] = time.perf_counter() - t_start
  with open(os.path.join(workdir, "summary.json"), "w") as f:
    json.dump(summary, f, indent=2)
  return summary
