"""Vector quantizer (VQ-VAE, van den Oord et al. 2017) as used by the Dynamics Tokenizer.

Paper, Section 3.1: the continuous dynamics e_t are "discretized via nearest-neighbor codebook
assignment" into tokens D_t, then "mapped back to their continuous embeddings via codebook lookup"
(z_t). The loss is the usual loss-based VQ (reference METRICS.md section 6):

  L_VQ = ||sg(e) - q||^2 + beta * ||e - sg(q)||^2,   q = C[argmin_i ||e - c_i||^2],   beta = 0.25,

with the straight-through estimator q_st = e + sg(q - e), so that the decoder's gradient reaches the
encoder unchanged. Both squared norms are means over tokens and code dimensions (the maskgit/VQGAN
convention), which keeps lambda_vq = 1.0 comparable across d_VQ.

Codebook collapse (few codes used) is the most reported failure of latent-action tokenizers; the
module therefore reports usage statistics (per-code counts, active codes, perplexity) in its aux
dict, and ``restart_dead_codes`` implements the usual remedy (re-seed codes whose usage EMA fell under
a threshold from current encoder outputs). The restart is off by default in the tokenizer config: the
paper's claim is that decoupling alone prevents collapse, and that must stay testable.

Letters: B batch, N tokens per example, M codes, D code width (d_VQ).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import flax.linen as nn


def nearest_code(e: jax.Array, codebook: jax.Array) -> jax.Array:
  """Index of the L2-nearest code for each vector. e [..., D], codebook [M, D] -> int32 [...]."""
  # ||e - c||^2 = ||e||^2 - 2 e.c + ||c||^2; ||e||^2 is constant per row, so it is left out.
  dist = -2.0 * jnp.einsum("...d,md->...m", e, codebook) + jnp.sum(codebook**2, axis=-1)
  return jnp.argmin(dist, axis=-1).astype(jnp.int32)


def usage_stats(indices: jax.Array, num_codes: int) -> dict[str, jax.Array]:
  """Per-code counts [M], active codes (codes used at least once) and perplexity exp(H(p))."""
  counts = jnp.sum(jax.nn.one_hot(indices.reshape(-1), num_codes, dtype=jnp.float32), axis=0)
  return {"counts": counts, **stats_from_counts(counts)}


def stats_from_counts(counts: jax.Array) -> dict[str, jax.Array]:
  """Active codes and perplexity from code counts [M] (works on numpy arrays too)."""
  p = counts / jnp.maximum(jnp.sum(counts), 1.0)
  entropy = -jnp.sum(jnp.where(p > 0, p * jnp.log(jnp.where(p > 0, p, 1.0)), 0.0))
  return {"active_codes": jnp.sum(counts > 0).astype(jnp.int32), "perplexity": jnp.exp(entropy)}


class VectorQuantizer(nn.Module):
  """Nearest-code quantization with a straight-through gradient.

  ``__call__(e [B, N, D]) -> (q_st [B, N, D], aux)``; aux holds ``indices`` int32 [B, N], ``loss``
  (codebook + beta * commitment), ``codebook_loss``, ``commitment_loss`` and the ``usage_stats``.
  """

  num_codes: int  # M
  dim: int  # D = d_VQ
  beta: float = 0.25  # commitment weight
  # Codes start at the scale of the (unit-variance) encoder outputs, so that at initialisation
  # every code is some encoder output's nearest neighbour rather than a point near the origin.
  init_std: float = 1.0
  # L2-normalise encoder outputs and codes before the lookup (ViT-VQGAN, Yu et al. 2022): the nearest
  # code by L2 distance is then the one of highest cosine similarity, and code usage is much less
  # sensitive to the encoder's output scale. Off = the plain VQ-VAE lookup.
  normalize: bool = False
  # SimVQ (Zhu et al. 2024, "Addressing representation collapse in vector quantized models with one
  # linear layer"): the codes are C = sg(B) W, a frozen basis B (the ``codebook`` param: random or
  # data-initialised) times one learned D x D matrix W (``codebook_proj``, identity at init). Every code
  # moves with W, so codes that are nobody's nearest neighbour still follow the encoder outputs instead
  # of being stranded where they started. Off = the codes themselves are the learned parameters.
  linear: bool = False

  def setup(self):
    self.codebook = self.param("codebook", nn.initializers.normal(self.init_std), (self.num_codes, self.dim))
    if self.linear:
      self.codebook_proj = self.param("codebook_proj", lambda _, shape: jnp.eye(shape[0]), (self.dim, self.dim))

  def __call__(self, e: jax.Array) -> tuple[jax.Array, dict[str, Any]]:
    if e.shape[-1] != self.dim:
      raise ValueError(f"VectorQuantizer: expected [..., {self.dim}], got {e.shape}")
    codebook = self._codes()
    e = _l2_normalize(e.astype(jnp.float32)) if self.normalize else e.astype(jnp.float32)
    indices = nearest_code(e, codebook)
    q = _lookup(codebook, indices)
    codebook_loss = jnp.mean((jax.lax.stop_gradient(e) - q) ** 2)
    commitment_loss = jnp.mean((e - jax.lax.stop_gradient(q)) ** 2)
    q_st = e + jax.lax.stop_gradient(q - e)
    aux = {
        "indices": indices,
        "loss": codebook_loss + self.beta * commitment_loss,
        "codebook_loss": codebook_loss,
        "commitment_loss": commitment_loss,
        **usage_stats(indices, self.num_codes),
    }
    return q_st, aux

  def _codes(self) -> jax.Array:
    codebook = self.codebook.astype(jnp.float32)
    if self.linear:
      codebook = jax.lax.stop_gradient(codebook) @ self.codebook_proj.astype(jnp.float32)
    return _l2_normalize(codebook) if self.normalize else codebook

  def embed(self, indices: jax.Array) -> jax.Array:
    """Codebook lookup: int [...] -> [..., D] (the normalised codes when ``normalize``)."""
    return _lookup(self._codes(), indices)


class FiniteScalarQuantizer(nn.Module):
  """Finite scalar quantization (FSQ; Mentzer et al. 2023, "Finite Scalar Quantization: VQ-VAE Made
  Simple") with the same interface as ``VectorQuantizer``: ``__call__(e [B, N, D]) -> (z_st, aux)``.

  e is projected to len(levels) scalars, each bounded by tanh to ``levels[i]`` values and rounded with a
  straight-through gradient; the code id is the mixed-radix number of the rounded digits, so there are
  prod(levels) codes (levels (4, 4, 4) = 64, the paper's M). The codes form a fixed grid, so none can be
  stranded far from the encoder's outputs (there is no codebook or commitment loss: ``loss`` is 0), and
  the rounding error is at most half a grid step whatever the encoder's output scale. How many codes
  are used still depends on how much the encoder's outputs vary. The rounded digits (scaled to [-1, 1])
  are projected back to D for the decoders.
  """

  levels: tuple[int, ...]
  dim: int  # D = d_VQ

  @property
  def num_codes(self) -> int:
    return int(np.prod(self.levels))

  def setup(self):
    self.down = nn.Dense(len(self.levels), name="down")
    self.up = nn.Dense(self.dim, name="up")

  def _bound(self, h: jax.Array) -> jax.Array:
    """h [..., d] -> values in (-(L-1)/2, (L-1)/2) per digit, shifted so that rounding gives L values."""
    levels = jnp.asarray(self.levels, jnp.float32)
    half = (levels - 1.0) * (1.0 - 1e-3) / 2.0
    offset = jnp.where(jnp.mod(levels, 2) == 0, 0.5, 0.0)
    shift = jnp.arctanh(offset / half)
    return jnp.tanh(h + shift) * half - offset

  def __call__(self, e: jax.Array) -> tuple[jax.Array, dict[str, Any]]:
    if e.shape[-1] != self.dim:
      raise ValueError(f"FiniteScalarQuantizer: expected [..., {self.dim}], got {e.shape}")
    b = self._bound(self.down(e.astype(jnp.float32)))
    rounded = jnp.round(b)  # integers in [-(L//2), (L-1)//2]
    digits = b + jax.lax.stop_gradient(rounded - b)  # straight-through
    indices = self._digits_to_index(rounded)
    zero = jnp.zeros((), jnp.float32)
    aux = {"indices": indices, "loss": zero, "codebook_loss": zero, "commitment_loss": zero,
           **usage_stats(indices, self.num_codes)}
    return self.up(self._scale(digits)), aux

  @property
  def _half(self) -> np.ndarray:
    """L // 2 per digit: the offset from rounded digits to [0, L), and their scale to [-1, 1]."""
    return np.asarray(self.levels, np.int32) // 2

  @property
  def _basis(self) -> np.ndarray:
    """Place values of the mixed-radix code id: 1, L_0, L_0 L_1, ..."""
    return np.cumprod((1,) + tuple(self.levels[:-1])).astype(np.int32)

  def _scale(self, digits: jax.Array) -> jax.Array:
    return digits / self._half.astype(np.float32)

  def _digits_to_index(self, digits: jax.Array) -> jax.Array:
    shifted = (digits + self._half).astype(jnp.int32)
    return jnp.sum(shifted * self._basis, axis=-1).astype(jnp.int32)

  def index_to_digits(self, indices: jax.Array) -> jax.Array:
    """Code ids [...] -> rounded digits [..., len(levels)] (the inverse of the mixed-radix id)."""
    shifted = (indices[..., None] // self._basis) % np.asarray(self.levels, np.int32)
    return (shifted - self._half).astype(jnp.float32)

  def embed(self, indices: jax.Array) -> jax.Array:
    """Code ids [...] -> z [..., D], the value ``__call__`` gives for that code."""
    return self.up(self._scale(self.index_to_digits(indices)))


def _lookup(codebook: jax.Array, indices: jax.Array) -> jax.Array:
  """codebook[indices] as a one-hot matmul: its gradient is a matmul too, not a scatter-add (M is small)."""
  return jax.nn.one_hot(indices, codebook.shape[0], dtype=codebook.dtype) @ codebook


def _l2_normalize(x: jax.Array, eps: float = 1e-6) -> jax.Array:
  return x * jax.lax.rsqrt(jnp.sum(x * x, axis=-1, keepdims=True) + eps)


def update_usage_ema(usage: jax.Array, counts: jax.Array, decay: float) -> jax.Array:
  """EMA of the per-code assignment frequency (a probability vector [M])."""
  freq = counts / jnp.maximum(jnp.sum(counts), 1.0)
  return decay * usage + (1.0 - decay) * freq


def restart_dead_codes(codebook: jax.Array, usage: jax.Array, candidates: jax.Array, rng: jax.Array,
                       threshold: float = 0.01, noise_std: float = 0.01
                       ) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Re-seed dead codes from current encoder outputs (the usual collapse remedy, off by default).

  Args:
    codebook: [M, D] codes.
    usage: [M] EMA of assignment frequencies (sums to about 1).
    candidates: [N, D] encoder outputs of the current batch, the pool new codes are drawn from.
    rng: PRNG key.
    threshold: a code is dead when its usage is below ``threshold / M`` (1% of uniform by default).
    noise_std: Gaussian noise added to re-seeded codes so that two restarts from one output differ.

  Returns:
    (new codebook [M, D], new usage [M] with restarted codes set to uniform 1/M, number restarted).
  """
  m = codebook.shape[0]
  dead = usage < threshold / m
  k_pick, k_noise = jax.random.split(rng)
  pick = jax.random.randint(k_pick, (m,), 0, candidates.shape[0])
  fresh = candidates[pick] + noise_std * jax.random.normal(k_noise, codebook.shape, codebook.dtype)
  new_codebook = jnp.where(dead[:, None], fresh.astype(codebook.dtype), codebook)
  new_usage = jnp.where(dead, 1.0 / m, usage)
  return new_codebook, new_usage, jnp.sum(dead).astype(jnp.int32)
