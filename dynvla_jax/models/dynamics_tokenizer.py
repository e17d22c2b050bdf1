"""The Dynamics Tokenizer of DynVLA (paper Section 3.1 and Appendix B), in Flax Linen.

Given two adjacent front-camera frames (O_t, O_{t+1}) the tokenizer produces 8 discrete *dynamics
tokens*: N_ego = 4 ego-centric and N_env = 4 environment-centric ones, each an index into its own VQ
codebook (M_ego = M_env = 64 codes of d_VQ = 32). The pieces, in the paper's notation:

  x_t, x_{t+1} = patchify(O_t), patchify(O_{t+1})                        (ViT patchifier)
  (e_ego, e_env) = E_dyn([x_t, x_{t+1}, Q_ego, Q_env])[query slots]       (L_Enc layers, then -> d_VQ)
  D_t = [D_ego, D_env] = nearest codes in C_ego, C_env;  z_t = codebook lookup of D_t
  a_hat = MLP_2(z_ego)                                                    (action regularization)
  O_hat_{t+1} = D_img([x_t, z_t]),  BEV_hat_{t+1} = D_bev([b_t, z_t])     (L_Dec layers each)

Design choices that the paper leaves open (each a config field):
  * Both decoders are *residual*: the image head predicts O_{t+1} - O_t and the BEV head adds a learned
    multiple of one_hot(BEV_t) to its logits. The heads start at zero, so an untrained decoder is the
    "copy the current frame" baseline and training only has to learn the change, which is exactly what
    the tokens are meant to carry.
  * Token ids are global: ego tokens are 0..M_ego-1 and env tokens M_ego..M_ego+M_env-1, so the 8
    tokens of a frame pair live in one vocabulary of M_ego + M_env = 128 ids, the "128 distinct
    discrete dynamics token types" the SFT vocabulary reserves (Appendix B).
  * The image decoder may patchify O_t finer than the encoder (``dec_patch_size``): the dynamics are
    coarse, the reconstruction is not. The action head predicts the motion relative to a fixed mean
    and scale (``action_mean``, ``action_scale``).
  * Ablations (the paper's Table 5): ``decouple=False`` uses one query set of N_ego + N_env tokens, one
    codebook of M_ego + M_env codes and no action head; ``image_branch`` / ``bev_branch`` drop a decoder.

Public entry points: ``Tokenizer(config)`` with ``init``, ``encode(params, O_t, O_t1) -> tokens``,
``decode(params, O_t, BEV_t, tokens) -> (image, bev_logits)`` and ``apply`` (the training forward).
Images are uint8 [B, H, W, 3] (or float in [-1, 1], e.g. a decoded frame fed back); BEV maps are
integer class maps [B, Hb, Wb]. Bad shapes, dtypes or value ranges raise ValueError(expected, got).

Letters: B batch, H x W image, Hb x Wb BEV, P patch side, S patches per frame, N = N_ego + N_env
tokens, D model width, V = d_VQ, C BEV classes, A = 3 action dims (dx, dy, dyaw).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import flax.linen as nn

from dynvla_jax import checks
from dynvla_jax.models import layers
from dynvla_jax.models import vq

Params = Any

# Model sizes, as in big_vision's ``decode_variant``: name -> (hidden, enc layers, dec layers, heads).
# "paper" is Appendix B exactly (hidden 1024, L_Enc 12, L_Dec 8).
VARIANTS: dict[str, dict[str, int]] = {
    "mu": dict(hidden=64, enc_layers=1, dec_layers=1, num_heads=2, mlp_dim=128),
    "S": dict(hidden=192, enc_layers=2, dec_layers=2, num_heads=3, mlp_dim=768),
    "B": dict(hidden=512, enc_layers=8, dec_layers=4, num_heads=8, mlp_dim=2048),
    "paper": dict(hidden=1024, enc_layers=12, dec_layers=8, num_heads=16, mlp_dim=4096),
}


_check = checks.checker("TokenizerConfig")
FRAME_FUSIONS = ("sequence", "tubelet", "conv")


@dataclasses.dataclass(frozen=True)
class TokenizerConfig:
  """Hyperparameters of the Dynamics Tokenizer (defaults: Appendix B token layout, a small width)."""

  # Inputs (set from the world config by the stage).
  image_size: tuple[int, int] = (64, 128)  # (H, W) of the camera frames
  bev_size: tuple[int, int] = (64, 64)  # (Hb, Wb) of the BEV class maps
  num_bev_classes: int = 6  # schema.NUM_BEV_CLASSES
  patch_size: int = 8  # image patch side P of the encoder
  # How E_dyn sees the two frames. "sequence" is the paper's [x_t, x_{t+1}, Q_ego, Q_env]: 2S patch
  # tokens, frame t and t+1 told apart by their position embeddings, so any comparison of the frames has
  # to be learned by attention. "tubelet" stacks each patch location's two frames along the channels
  # (VideoMAE's two-frame tubelets): S tokens of 2*P*P*3 values, whose linear embedding can take the
  # frame difference directly, and half the encoder sequence. "conv" stacks the two whole frames along
  # the channels and runs a convolutional stem over them (log2 P stride-2 3x3 convolutions, widths
  # doubling up to ``hidden``, GELU between; Xiao et al. 2021, "Early convolutions help transformers see
  # better"): S tokens, each seeing both frames' pixels through nonlinear local filters, as an
  # early-fusion CNN does. Needs a power-of-two ``patch_size``.
  frame_fusion: str = "sequence"
  # Image patch side of the image decoder (0 = patch_size). The decoder's head maps one token to P*P*3
  # pixels: with P = 16 at width 192 it cannot re-draw shifted texture, so a finer decoder patch buys
  # reconstruction detail while the encoder keeps coarse, cheap patches for the dynamics.
  dec_patch_size: int = 0
  bev_patch_size: int = 8  # BEV patch side
  # Transformer (see VARIANTS).
  hidden: int = 128  # model width D (paper: 1024)
  enc_layers: int = 3  # L_Enc (paper: 12)
  dec_layers: int = 2  # L_Dec of each decoder (paper: 8)
  num_heads: int = 2  # attention heads (head width = hidden / num_heads)
  mlp_dim: int = 512  # MLP width inside each block (4 * hidden as in ViT)
  # Dynamics tokens (Appendix B).
  n_ego: int = 4  # N_ego ego-centric tokens
  n_env: int = 4  # N_env environment-centric tokens
  m_ego: int = 64  # M_ego codes in C_ego
  m_env: int = 64  # M_env codes in C_env
  d_vq: int = 32  # d_VQ code width
  vq_beta: float = 0.25  # commitment weight beta
  codebook_init_std: float = 1.0  # std of the initial codes (the encoder outputs have about unit scale)
  vq_normalize: bool = False  # L2-normalise e and codes before the lookup (cosine-similarity VQ)
  vq_linear: bool = False  # SimVQ codes: frozen basis times one learned linear map (models.vq)
  # "vq": the paper's nearest-code VQ with learned codebooks; "fsq": finite scalar quantization
  # (models.vq.FiniteScalarQuantizer), a fixed grid of prod(fsq_levels) codes per codebook, none of which
  # can be stranded, and no VQ loss. The vq_* fields above apply to "vq" only.
  quantizer: str = "vq"
  fsq_levels: tuple[int, ...] = (4, 4, 4)  # digits per FSQ code; prod = codes per codebook (4*4*4 = 64)
  # Ablation switches (paper Table 5).
  decouple: bool = True  # separate ego/env queries + codebooks + action regularization
  image_branch: bool = True  # train / run the image decoder D_img
  bev_branch: bool = True  # train / run the BEV decoder D_bev
  # Action regularization head: two-layer MLP from the ego tokens' embeddings.
  action_hidden: int = 256  # width of its hidden layer
  # The head predicts (a - action_mean) / action_scale: per-dimension statistics of (dx m, dy m, dyaw rad)
  # per frame pair, about the world's (mean 8.3, 0, 0; std 3.6, 0.42, 0.14 at 1 s). Without the mean the
  # output bias alone needs thousands of Adam steps to reach dx ~ 8 m; the loss divides the error by the
  # scale so that no dimension dominates L_act.
  action_mean: tuple[float, float, float] = (8.0, 0.0, 0.0)
  action_scale: tuple[float, float, float] = (4.0, 0.5, 0.15)
  # Numerics.
  dtype: str = "float32"  # compute dtype ("bfloat16" on accelerators); params stay float32
  remat: bool = False  # rematerialise transformer blocks (memory at paper size)

  def __post_init__(self):
    for f in ("image_size", "bev_size"):
      v = getattr(self, f)
      _check(isinstance(v, tuple) and len(v) == 2 and all(isinstance(i, int) and i > 0 for i in v), f,
             "a (height, width) tuple of positive ints", v)
    _check(self.image_size[0] % self.patch_size == 0 and self.image_size[1] % self.patch_size == 0,
           "patch_size", f"a divisor of both image sides {self.image_size}", self.patch_size)
    _check(self.dec_patch_size >= 0 and self.image_size[0] % self.img_dec_patch == 0
           and self.image_size[1] % self.img_dec_patch == 0, "dec_patch_size",
           f"0 or a divisor of both image sides {self.image_size}", self.dec_patch_size)
    _check(self.bev_size[0] % self.bev_patch_size == 0 and self.bev_size[1] % self.bev_patch_size == 0,
           "bev_patch_size", f"a divisor of both BEV sides {self.bev_size}", self.bev_patch_size)
    for f in ("hidden", "enc_layers", "dec_layers", "num_heads", "mlp_dim", "n_ego", "n_env", "m_ego",
              "m_env", "d_vq", "action_hidden", "num_bev_classes"):
      v = getattr(self, f)
      _check(isinstance(v, int) and v >= 1, f, "an int >= 1", v)
    _check(self.hidden % self.num_heads == 0, "num_heads", f"a divisor of hidden={self.hidden}",
           self.num_heads)
    _check(0.0 <= self.vq_beta <= 10.0, "vq_beta", "a float in [0, 10]", self.vq_beta)
    _check(self.image_branch or self.bev_branch, "image_branch/bev_branch", "at least one decoder on",
           (self.image_branch, self.bev_branch))
    _check(len(self.action_scale) == 3 and all(s > 0 for s in self.action_scale), "action_scale",
           "three positive floats", self.action_scale)
    _check(len(self.action_mean) == 3, "action_mean", "three floats", self.action_mean)
    _check(self.dtype in ("float32", "bfloat16"), "dtype", "'float32' or 'bfloat16'", self.dtype)
    _check(self.quantizer in ("vq", "fsq"), "quantizer", "'vq' or 'fsq'", self.quantizer)
    _check(self.frame_fusion in FRAME_FUSIONS, "frame_fusion", f"one of {FRAME_FUSIONS}", self.frame_fusion)
    if self.frame_fusion == "conv":
      _check(layers.conv_stem_fits(self.patch_size), "patch_size",
             "a power of two >= 2 for frame_fusion='conv' (one stride-2 convolution per halving)",
             self.patch_size)
    if self.quantizer == "fsq":
      _check(isinstance(self.fsq_levels, tuple) and len(self.fsq_levels) >= 1
             and all(isinstance(v, int) and v >= 2 for v in self.fsq_levels), "fsq_levels",
             "a tuple of ints >= 2", self.fsq_levels)
      sizes = sorted(set(self.codebooks.values()))
      _check(sizes == [int(np.prod(self.fsq_levels))], "fsq_levels",
             f"levels whose product is the codebook size {sizes} (e.g. (4, 4, 4) for 64)", self.fsq_levels)

  # Derived sizes ------------------------------------------------------------------------------------
  @property
  def num_tokens(self) -> int:
    """Dynamics tokens per frame pair, N = N_ego + N_env (8 in the paper)."""
    return self.n_ego + self.n_env

  @property
  def vocab_size(self) -> int:
    """Distinct token ids, M_ego + M_env (128 in the paper), with or without decoupling."""
    return self.m_ego + self.m_env

  @property
  def num_patches(self) -> int:
    return (self.image_size[0] // self.patch_size) * (self.image_size[1] // self.patch_size)

  @property
  def num_enc_patches(self) -> int:
    """Patch tokens in the encoder's sequence: 2S for "sequence", S for "tubelet" and "conv"."""
    return self.num_patches * (2 if self.frame_fusion == "sequence" else 1)

  @property
  def img_dec_patch(self) -> int:
    """Patch side of the image decoder."""
    return self.dec_patch_size or self.patch_size

  @property
  def num_dec_patches(self) -> int:
    return (self.image_size[0] // self.img_dec_patch) * (self.image_size[1] // self.img_dec_patch)

  @property
  def num_bev_patches(self) -> int:
    return (self.bev_size[0] // self.bev_patch_size) * (self.bev_size[1] // self.bev_patch_size)

  @property
  def codebooks(self) -> dict[str, int]:
    """Codebook name -> size: {"ego": M_ego, "env": M_env}, or {"joint": M_ego + M_env} when coupled."""
    return {"ego": self.m_ego, "env": self.m_env} if self.decouple else {"joint": self.vocab_size}

  def token_range(self) -> tuple[np.ndarray, np.ndarray]:
    """Per-slot [low, high) of valid token ids, int arrays [N]."""
    n = self.num_tokens
    if not self.decouple:
      return np.zeros(n, np.int32), np.full(n, self.vocab_size, np.int32)
    low = np.array([0] * self.n_ego + [self.m_ego] * self.n_env, np.int32)
    high = np.array([self.m_ego] * self.n_ego + [self.vocab_size] * self.n_env, np.int32)
    return low, high


# Input checks and conversion ------------------------------------------------------------------------
def _concrete(x: Any) -> bool:
  return not isinstance(x, jax.core.Tracer)


def check_images(x: Any, name: str, size: tuple[int, int]) -> None:
  """Camera frames: uint8 [B, H, W, 3] in [0, 255] or float [B, H, W, 3] in [-1, 1]."""
  h, w = size
  shape = tuple(getattr(x, "shape", ()))
  if len(shape) != 4 or shape[1:] != (h, w, 3):
    raise ValueError(f"{name}: expected shape [B, {h}, {w}, 3], got {list(shape)}")
  dtype = jnp.dtype(x.dtype)
  if dtype == jnp.uint8:
    return
  if not jnp.issubdtype(dtype, jnp.floating):
    raise ValueError(f"{name}: expected dtype uint8 (or float in [-1, 1]), got {dtype}")
  if _concrete(x) and x.size:
    lo, hi = float(np.min(x)), float(np.max(x))
    if not (np.isfinite(lo) and np.isfinite(hi) and lo >= -1.0 - 1e-3 and hi <= 1.0 + 1e-3):
      raise ValueError(f"{name}: expected float values in [-1, 1], got range [{lo}, {hi}]")


def check_bev(x: Any, name: str, size: tuple[int, int], num_classes: int) -> None:
  """BEV class maps: integer [B, Hb, Wb] with values in [0, num_classes)."""
  hb, wb = size
  shape = tuple(getattr(x, "shape", ()))
  if len(shape) != 3 or shape[1:] != (hb, wb):
    raise ValueError(f"{name}: expected shape [B, {hb}, {wb}], got {list(shape)}")
  dtype = jnp.dtype(x.dtype)
  if not jnp.issubdtype(dtype, jnp.integer):
    raise ValueError(f"{name}: expected an integer dtype (uint8 class ids), got {dtype}")
  if _concrete(x) and x.size:
    lo, hi = int(np.min(x)), int(np.max(x))
    if lo < 0 or hi >= num_classes:
      raise ValueError(f"{name}: expected class ids in [0, {num_classes}), got range [{lo}, {hi}]")


def check_tokens(x: Any, config: TokenizerConfig, name: str = "tokens") -> None:
  """Dynamics tokens: integer [B, N] with slot-wise ranges from ``config.token_range()``."""
  shape = tuple(getattr(x, "shape", ()))
  if len(shape) != 2 or shape[1] != config.num_tokens:
    raise ValueError(f"{name}: expected shape [B, {config.num_tokens}], got {list(shape)}")
  if not jnp.issubdtype(jnp.dtype(x.dtype), jnp.integer):
    raise ValueError(f"{name}: expected an integer dtype, got {jnp.dtype(x.dtype)}")
  if _concrete(x) and x.size:
    low, high = config.token_range()
    arr = np.asarray(x)
    bad = (arr < low) | (arr >= high)
    if bad.any():
      b, n = np.argwhere(bad)[0]
      raise ValueError(f"{name}: expected slot {n} ids in [{low[n]}, {high[n]}), got {int(arr[b, n])} "
                       f"(example {b})")


def _same_batch(**arrays: Any) -> None:
  sizes = {k: v.shape[0] for k, v in arrays.items()}
  if len(set(sizes.values())) > 1:
    raise ValueError(f"batch sizes: expected equal leading dims, got {sizes}")


def image_to_float(x: jax.Array) -> jax.Array:
  """uint8 [0, 255] -> float32 [-1, 1]; float input is taken as already in [-1, 1]."""
  if x.dtype == jnp.uint8:
    return x.astype(jnp.float32) / 127.5 - 1.0
  return x.astype(jnp.float32)


def image_to_uint8(x: jax.Array) -> jax.Array:
  """float [-1, 1] -> uint8 [0, 255] (clipped)."""
  return jnp.clip(jnp.round((x + 1.0) * 127.5), 0, 255).astype(jnp.uint8)


# The module -----------------------------------------------------------------------------------------
class DynamicsTokenizer(nn.Module):
  """The Dynamics Tokenizer. ``__call__(O_t, O_t1, BEV_t) -> (out, aux)``, see the module docstring."""

  config: TokenizerConfig

  def setup(self):
    c = self.config
    dt = jnp.dtype(c.dtype)
    tr = functools.partial(layers.Transformer, num_heads=c.num_heads, mlp_dim=c.mlp_dim, dtype=dt,
                           remat=c.remat)
    # Encoder E_dyn over [x_t, x_{t+1}, Q_ego, Q_env]. Frame t and t+1 get distinct position
    # embeddings (or, fused as tubelets, distinct input channels): the order of the two frames is what
    # gives the dynamics a direction.
    if c.frame_fusion == "conv":
      self.enc_stem = layers.ConvStem(c.hidden, c.patch_size, dtype=dt, name="enc_stem")
    self.enc_embed = nn.Dense(c.hidden, dtype=dt, name="enc_embed")
    self.enc_pos = layers.PosEmbed(c.num_enc_patches, name="enc_pos")
    if c.decouple:
      self.q_ego = self.param("q_ego", nn.initializers.normal(0.02), (c.n_ego, c.hidden))
      self.q_env = self.param("q_env", nn.initializers.normal(0.02), (c.n_env, c.hidden))
    else:
      self.queries = self.param("queries", nn.initializers.normal(0.02), (c.num_tokens, c.hidden))
    self.encoder = tr(depth=c.enc_layers, name="encoder")
    self.to_vq = nn.Dense(c.d_vq, name="to_vq")

    def quantizer(num_codes: int, name: str) -> nn.Module:
      if c.quantizer == "fsq":
        return vq.FiniteScalarQuantizer(c.fsq_levels, c.d_vq, name=name)
      return vq.VectorQuantizer(num_codes, dim=c.d_vq, beta=c.vq_beta, init_std=c.codebook_init_std,
                                normalize=c.vq_normalize, linear=c.vq_linear, name=name)

    if c.decouple:
      self.vq_ego = quantizer(c.m_ego, "vq_ego")
      self.vq_env = quantizer(c.m_env, "vq_env")
      self.act_fc1 = nn.Dense(c.action_hidden, name="action_fc1")
      self.act_fc2 = nn.Dense(3, name="action_fc2")
    else:
      self.vq_joint = quantizer(c.vocab_size, "vq_joint")
    zeros = nn.initializers.zeros
    if c.image_branch:
      self.img_embed = nn.Dense(c.hidden, dtype=dt, name="img_embed")
      self.img_pos = layers.PosEmbed(c.num_dec_patches + c.num_tokens, name="img_pos")
      self.img_z = nn.Dense(c.hidden, dtype=dt, name="img_z_embed")
      self.img_decoder = tr(depth=c.dec_layers, name="img_decoder")
      self.img_head = nn.Dense(c.img_dec_patch**2 * 3, kernel_init=zeros, name="img_head")
    if c.bev_branch:
      self.bev_embed = nn.Dense(c.hidden, dtype=dt, name="bev_embed")
      self.bev_pos = layers.PosEmbed(c.num_bev_patches + c.num_tokens, name="bev_pos")
      self.bev_z = nn.Dense(c.hidden, dtype=dt, name="bev_z_embed")
      self.bev_decoder = tr(depth=c.dec_layers, name="bev_decoder")
      self.bev_head = nn.Dense(c.bev_patch_size**2 * c.num_bev_classes, kernel_init=zeros, name="bev_head")
      # Starting at 3 makes the untrained decoder put about 0.8 probability on the current class.
      self.bev_copy_gain = self.param("bev_copy_gain", nn.initializers.constant(3.0), ())

  # Encoder ------------------------------------------------------------------------------------------
  def encode_continuous(self, obs_t: jax.Array, obs_t1: jax.Array) -> jax.Array:
    """(O_t, O_{t+1}) [B, H, W, 3] -> continuous dynamics e_t [B, N, V]."""
    c = self.config
    check_images(obs_t, "O_t", c.image_size)
    check_images(obs_t1, "O_t1", c.image_size)
    if c.frame_fusion == "conv":
      pair = jnp.concatenate([image_to_float(obs_t), image_to_float(obs_t1)], axis=-1)  # [B, H, W, 6]
      x = self.enc_stem(pair.astype(c.dtype))  # [B, S, D]
    else:
      x_t = layers.patchify(image_to_float(obs_t), c.patch_size)  # [B, S, P*P*3]
      x_t1 = layers.patchify(image_to_float(obs_t1), c.patch_size)
      # [B, 2S, P*P*3] as a sequence, [B, S, 2*P*P*3] as tubelets
      x = jnp.concatenate([x_t, x_t1], axis=1 if c.frame_fusion == "sequence" else 2)
    x = self.enc_pos(self.enc_embed(x.astype(c.dtype)))
    q = jnp.concatenate([self.q_ego, self.q_env]) if c.decouple else self.queries
    q = jnp.broadcast_to(q.astype(x.dtype)[None], (x.shape[0],) + q.shape)
    h = self.encoder(jnp.concatenate([x, q], axis=1))
    return self.to_vq(h[:, -c.num_tokens:].astype(jnp.float32))

  def quantize(self, e: jax.Array) -> tuple[jax.Array, jax.Array, dict[str, Any]]:
    """e [B, N, V] -> (z_t [B, N, V] straight-through, global token ids [B, N], per-codebook aux)."""
    c = self.config
    if not c.decouple:
      z, aux = self.vq_joint(e)
      return z, aux["indices"], {"joint": aux}
    z_ego, a_ego = self.vq_ego(e[:, :c.n_ego])
    z_env, a_env = self.vq_env(e[:, c.n_ego:])
    tokens = jnp.concatenate([a_ego["indices"], a_env["indices"] + c.m_ego], axis=1)
    return jnp.concatenate([z_ego, z_env], axis=1), tokens, {"ego": a_ego, "env": a_env}

  def embed_tokens(self, tokens: jax.Array) -> jax.Array:
    """Global token ids [B, N] -> z_t [B, N, V] (codebook lookup)."""
    c = self.config
    if not c.decouple:
      return self.vq_joint.embed(tokens)
    return jnp.concatenate([self.vq_ego.embed(tokens[:, :c.n_ego]),
                            self.vq_env.embed(tokens[:, c.n_ego:] - c.m_ego)], axis=1)

  def encode(self, obs_t: jax.Array, obs_t1: jax.Array) -> jax.Array:
    """(O_t, O_{t+1}) -> dynamics tokens D_t, int32 [B, N]."""
    _, tokens, _ = self.quantize(self.encode_continuous(obs_t, obs_t1))
    return tokens

  # Decoders -----------------------------------------------------------------------------------------
  def predict_action(self, z: jax.Array) -> jax.Array:
    """Ego tokens' embeddings z_ego [B, N_ego, V] (or all of z) -> a_hat [B, 3] in (m, m, rad)."""
    c = self.config
    h = z[:, :c.n_ego].reshape(z.shape[0], -1)
    h = self.act_fc2(nn.gelu(self.act_fc1(h), approximate=True))
    return jnp.asarray(c.action_mean, jnp.float32) + h * jnp.asarray(c.action_scale, jnp.float32)

  def decode_image(self, obs_t: jax.Array, z: jax.Array) -> jax.Array:
    """D_img([x_t, z_t]): O_t [B, H, W, 3], z [B, N, V] -> O_hat_{t+1} float [B, H, W, 3], about [-1, 1]."""
    c = self.config
    check_images(obs_t, "O_t", c.image_size)
    img = image_to_float(obs_t)
    x = self.img_embed(layers.patchify(img, c.img_dec_patch).astype(c.dtype))
    h = self.img_pos(jnp.concatenate([x, self.img_z(z.astype(c.dtype))], axis=1))
    h = self.img_decoder(h)[:, :c.num_dec_patches]
    delta = self.img_head(h.astype(jnp.float32))
    return img + layers.unpatchify(delta, c.img_dec_patch, *c.image_size)

  def decode_bev(self, bev_t: jax.Array, z: jax.Array) -> jax.Array:
    """D_bev([b_t, z_t]): BEV_t int [B, Hb, Wb], z [B, N, V] -> BEV_{t+1} logits float32 [B, Hb, Wb, C]."""
    c = self.config
    check_bev(bev_t, "BEV_t", c.bev_size, c.num_bev_classes)
    onehot = jax.nn.one_hot(bev_t, c.num_bev_classes, dtype=jnp.float32)
    b = self.bev_embed(layers.patchify(onehot, c.bev_patch_size).astype(c.dtype))
    h = self.bev_pos(jnp.concatenate([b, self.bev_z(z.astype(c.dtype))], axis=1))
    h = self.bev_decoder(h)[:, :c.num_bev_patches]
    logits = layers.unpatchify(self.bev_head(h.astype(jnp.float32)), c.bev_patch_size, *c.bev_size)
    return logits + self.bev_copy_gain * onehot

  def decode(self, obs_t: jax.Array, bev_t: jax.Array, tokens: jax.Array
             ) -> tuple[jax.Array | None, jax.Array | None]:
    """(O_t, BEV_t, D_t) -> (O_hat_{t+1} or None, BEV_hat_{t+1} logits or None) for disabled branches."""
    c = self.config
    z = self.embed_tokens(tokens)
    image = self.decode_image(obs_t, z) if c.image_branch else None
    bev = self.decode_bev(bev_t, z) if c.bev_branch else None
    return image, bev

  # Training forward ---------------------------------------------------------------------------------
  def __call__(self, obs_t: jax.Array, obs_t1: jax.Array, bev_t: jax.Array, quantize: Any = True
               ) -> tuple[dict[str, jax.Array], dict[str, Any]]:
    """The whole tokenizer on a frame pair.

    ``quantize``: a bool, or a traced bool scalar (one compiled step either way). False feeds the
    decoders and the action head the continuous e_t instead of z_t and zeroes the VQ loss (the stage's
    ``codebook.quantize_after`` warm-up); the tokens are still those e_t would be quantized to.

    Returns:
      out: ``image`` [B, H, W, 3] (if the image branch is on), ``bev_logits`` [B, Hb, Wb, C] (if the BEV
        branch is on), ``action`` [B, 3] (if decoupled).
      aux: ``tokens`` int32 [B, N], ``e`` [B, N, V] continuous dynamics, ``vq`` {codebook name: the
        quantizer's aux}, ``vq_loss`` (sum over codebooks).
    """
    c = self.config
    _same_batch(O_t=obs_t, O_t1=obs_t1, BEV_t=bev_t)
    e = self.encode_continuous(obs_t, obs_t1)
    z, tokens, vq_aux = self.quantize(e)
    vq_loss = sum(a["loss"] for a in vq_aux.values())
    if quantize is not True:
      z = jnp.where(quantize, z, e)
      vq_loss = jnp.where(quantize, vq_loss, 0.0)
    out = {}
    if c.image_branch:
      out["image"] = self.decode_image(obs_t, z)
    if c.bev_branch:
      out["bev_logits"] = self.decode_bev(bev_t, z)
    if c.decouple:
      out["action"] = self.predict_action(z)
    aux = {"tokens": tokens, "e": e, "vq": vq_aux, "vq_loss": vq_loss}
    return out, aux


# Pure-function facade -------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Tokenizer:
  """The tokenizer as pure functions of ``params`` (what SFT and RFT call).

  ``encode`` / ``decode`` validate their inputs on the host (shape, dtype, value range) and run a
  jit-compiled apply; they compile once per input shape.
  """

  config: TokenizerConfig

  @property
  def module(self) -> DynamicsTokenizer:
    return DynamicsTokenizer(self.config)

  def dummy_inputs(self, batch: int = 1) -> tuple[jax.Array, jax.Array, jax.Array]:
    h, w = self.config.image_size
    img = jnp.zeros((batch, h, w, 3), jnp.uint8)
    return img, img, jnp.zeros((batch,) + self.config.bev_size, jnp.uint8)

  def init(self, rng: jax.Array) -> Params:
    """Fresh parameters (jitted; the train loop initialises through ``train.state`` with shardings)."""
    return _init_jit(self.module, rng)

  def apply(self, params: Params, obs_t: jax.Array, obs_t1: jax.Array, bev_t: jax.Array,
            quantize: Any = True) -> tuple[dict[str, jax.Array], dict[str, Any]]:
    """The training forward ``DynamicsTokenizer.__call__`` (traceable; checks shapes and dtypes)."""
    return self.module.apply({"params": params}, obs_t, obs_t1, bev_t, quantize)

  def encode(self, params: Params, obs_t: jax.Array, obs_t1: jax.Array) -> jax.Array:
    """(O_t, O_{t+1}) uint8 [B, H, W, 3] -> dynamics tokens int32 [B, N_ego + N_env]."""
    c = self.config
    check_images(obs_t, "O_t", c.image_size)
    check_images(obs_t1, "O_t1", c.image_size)
    _same_batch(O_t=obs_t, O_t1=obs_t1)
    return _encode_jit(self.module, params, obs_t, obs_t1)

  def decode(self, params: Params, obs_t: jax.Array, bev_t: jax.Array, tokens: jax.Array
             ) -> tuple[jax.Array | None, jax.Array | None]:
    """(O_t, BEV_t, D_t) -> (O_hat_{t+1} float [B, H, W, 3] in about [-1, 1], BEV logits [B, Hb, Wb, C]).

    A disabled branch returns None. ``tokens`` may come from another scene: that is how the paper
    shows dynamics transfer (Fig. 6).
    """
    c = self.config
    check_images(obs_t, "O_t", c.image_size)
    check_bev(bev_t, "BEV_t", c.bev_size, c.num_bev_classes)
    check_tokens(tokens, c)
    _same_batch(O_t=obs_t, BEV_t=bev_t, tokens=tokens)
    return _decode_jit(self.module, params, obs_t, bev_t, tokens)


@functools.partial(jax.jit, static_argnums=0)
def _init_jit(module: DynamicsTokenizer, rng: jax.Array) -> Params:
  return module.init(rng, *Tokenizer(module.config).dummy_inputs())["params"]


@functools.partial(jax.jit, static_argnums=0)
def _encode_jit(module: DynamicsTokenizer, params: Params, obs_t: jax.Array, obs_t1: jax.Array) -> jax.Array:
  return module.apply({"params": params}, obs_t, obs_t1, method=DynamicsTokenizer.encode)


@functools.partial(jax.jit, static_argnums=0)
def _decode_jit(module: DynamicsTokenizer, params: Params, obs_t: jax.Array, bev_t: jax.Array,
                tokens: jax.Array):
  return module.apply({"params": params}, obs_t, bev_t, tokens, method=DynamicsTokenizer.decode)
