"""ViT building blocks shared by the Dynamics Tokenizer and later policy models.

The paper (Section 3.1) maps images and BEV maps to patch sequences "using a ViT patchifier" and runs
plain Transformer layers over them; this file holds those pieces as small ``@nn.compact`` modules in
the style of big_vision's ``models/vit.py``: pre-LayerNorm blocks, learned position embeddings and a
fused QKV projection (one big matmul instead of three small ones, which matters on CPU).

Letters: B batch, S sequence, D model width, H heads, K head width, F MLP width, P patch side, C channels.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

Dtype = jnp.dtype | str


def patchify(x: jax.Array, patch: int) -> jax.Array:
  """[B, Hh*P, Ww*P, C] -> [B, Hh*Ww, P*P*C], patches in row-major order (rows of patches first)."""
  b, h, w, c = x.shape
  if h % patch or w % patch:
    raise ValueError(f"patchify: expected height and width divisible by {patch}, got {(h, w)}")
  x = x.reshape(b, h // patch, patch, w // patch, patch, c)
  x = x.transpose(0, 1, 3, 2, 4, 5)
  return x.reshape(b, (h // patch) * (w // patch), patch * patch * c)


def unpatchify(x: jax.Array, patch: int, height: int, width: int) -> jax.Array:
  """The inverse of ``patchify``: [B, Hh*Ww, P*P*C] -> [B, Hh*P, Ww*P, C]."""
  b, n, d = x.shape
  hh, ww = height // patch, width // patch
  c = d // (patch * patch)
  if hh * ww != n or c * patch * patch != d:
    raise ValueError(f"unpatchify: expected [B, {hh * ww}, {patch}*{patch}*C], got {x.shape}")
  x = x.reshape(b, hh, ww, patch, patch, c).transpose(0, 1, 3, 2, 4, 5)
  return x.reshape(b, height, width, c)


class PosEmbed(nn.Module):
  """Adds a learned position embedding of shape [S, D] (one per sequence slot)."""

  length: int
  init_std: float = 0.02

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    pe = self.param("pos_embedding", nn.initializers.normal(self.init_std), (self.length, x.shape[-1]))
    return x + pe.astype(x.dtype)[None]


def conv_stem_fits(patch: int) -> bool:
  """Whether ``ConvStem`` can make patches of this side: a power of two >= 2 (one stride-2 conv per halving)."""
  return patch >= 2 and patch & (patch - 1) == 0


def conv_stem_widths(hidden: int, patch: int) -> tuple[int, ...]:
  """Output widths of ``ConvStem``'s log2(patch) convolutions: doubling up to ``hidden``, at least 8."""
  if not conv_stem_fits(patch):
    raise ValueError(f"ConvStem: expected a power-of-two patch >= 2, got {patch}")
  n = patch.bit_length() - 1
  return tuple(max(hidden >> (n - 1 - i), 8) for i in range(n))


class ConvStem(nn.Module):
  """A convolutional patchifier: [B, Hh*P, Ww*P, C] -> [B, Hh*Ww, D], patches in ``patchify``'s order.

  log2(P) stride-2 3x3 convolutions whose widths double up to D (D / 2^(n-1), ..., D / 2, D; at least
  8), GELU between them; the last has no activation (the caller's Dense is the 1x1 projection of Xiao
  et al. 2021). Every output token sees a (2P - 1)-pixel window of all input channels through nonlinear
  filters, where ``patchify`` + Dense is one linear map of its own P x P pixels.
  """

  hidden: int
  patch: int
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    widths = conv_stem_widths(self.hidden, self.patch)
    b, h, w, _ = x.shape
    if h % self.patch or w % self.patch:
      raise ValueError(f"ConvStem: expected height and width divisible by {self.patch}, got {(h, w)}")
    for i, width in enumerate(widths):
      x = nn.Conv(width, (3, 3), strides=(2, 2), padding="SAME", dtype=self.dtype, name=f"conv{i}")(x)
      if i < len(widths) - 1:
        x = nn.gelu(x, approximate=True)
    return x.reshape(b, (h // self.patch) * (w // self.patch), x.shape[-1])


class MlpBlock(nn.Module):
  """Dense(F) -> GELU -> Dense(D)."""

  mlp_dim: int
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    d = x.shape[-1]
    x = nn.Dense(self.mlp_dim, dtype=self.dtype, kernel_init=nn.initializers.xavier_uniform(),
                 bias_init=nn.initializers.normal(1e-6), name="fc1")(x)
    # tanh-approximate GELU: cheaper than erf on CPU and what most JAX ViTs use.
    x = nn.gelu(x, approximate=True)
    return nn.Dense(d, dtype=self.dtype, kernel_init=nn.initializers.xavier_uniform(),
                    bias_init=nn.initializers.normal(1e-6), name="fc2")(x)


class Attention(nn.Module):
  """Bidirectional multi-head self-attention with a fused QKV projection."""

  num_heads: int
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    b, s, d = x.shape
    if d % self.num_heads:
      raise ValueError(f"Attention: expected width divisible by {self.num_heads} heads, got {d}")
    k_dim = d // self.num_heads
    qkv = nn.DenseGeneral((3, self.num_heads, k_dim), dtype=self.dtype,
                          kernel_init=nn.initializers.xavier_uniform(), name="qkv")(x)  # [B, S, 3, H, K]
    q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
    logits = jnp.einsum("bshk,bthk->bhst", q, k) / jnp.sqrt(k_dim).astype(x.dtype)
    # Softmax in fp32 whatever the compute dtype: bf16 logits lose the small attention weights.
    probs = jax.nn.softmax(logits.astype(jnp.float32), axis=-1).astype(x.dtype)
    out = jnp.einsum("bhst,bthk->bshk", probs, v)
    return nn.DenseGeneral(d, axis=(-2, -1), dtype=self.dtype,
                           kernel_init=nn.initializers.xavier_uniform(), name="out")(out)


class Block(nn.Module):
  """Pre-LayerNorm transformer block: x + Attn(LN(x)), then x + MLP(LN(x))."""

  num_heads: int
  mlp_dim: int
  dtype: Dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    y = nn.LayerNorm(dtype=self.dtype, name="ln1")(x)
    x = x + Attention(self.num_heads, dtype=self.dtype, name="attn")(y)
    y = nn.LayerNorm(dtype=self.dtype, name="ln2")(x)
    return x + MlpBlock(self.mlp_dim, dtype=self.dtype, name="mlp")(y)


class Transformer(nn.Module):
  """``depth`` pre-LN blocks followed by a final LayerNorm (needed because the blocks are pre-LN)."""

  depth: int
  num_heads: int
  mlp_dim: int
  dtype: Dtype = jnp.float32
  remat: bool = False  # rematerialise each block in the backward pass (saves memory at paper size)

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    block = nn.remat(Block) if self.remat else Block
    for i in range(self.depth):
      x = block(self.num_heads, self.mlp_dim, dtype=self.dtype, name=f"block{i}")(x)
    return nn.LayerNorm(dtype=self.dtype, name="ln_final")(x)
