"""The DynVLA policy: a prefix-LM transformer over the driving context, with a KV cache (Sec. 3.2).

The paper fine-tunes EMU3 (a decoder-only multimodal LM); here the same interface is a transformer
trained from scratch on the world, sized by ``VARIANTS``. One sequence per example:

    prefix  = [image patches of O_{t-1}, O_t (frame + patch position embeddings),
               ego state S_t (one token, an MLP of the normalised state),
               instruction words T_t (token + position embeddings), BOS]          P tokens
    targets = y_0 .. y_{L-1}  (``policy.vocab``: [BOD, D.., EOD, BOA, A.., EOA])

With ``symbol_position`` each target token also gets an embedding of the FAST symbols emitted up to and
including it (teacher forcing counts them from the targets, ``step`` is given the decode loop's count).

The prefix attends bidirectionally inside itself; target positions attend to the whole prefix and
causally to earlier targets (a prefix-LM mask: position i sees j iff j < P or j <= i). The output at
the BOS position predicts y_0 and the output at y_i predicts y_{i+1}.

Because no prefix position ever attends to a target, the prefix keys / values do not depend on what
is generated: ``prefill`` computes them once (and a GRPO group shares them), then ``step`` appends one
token at a time into a fixed-size cache [B H, P + L, K] (``lax.dynamic_update_slice`` at a traced
index, so the whole decode loop is one compiled ``while_loop``). Teacher forcing (``__call__``) splits the
sequence the same way: the prefix runs once per context and the targets attend to its keys, so the G
rows of a GRPO group share one prefix pass.

Letters: B batch (contexts), R target rows (B G), F frames, N patches per frame, P prefix length, L target length, S query length,
T key length (cache), D width, H heads, K head width, V vocabulary.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from dynvla_jax import checks
from dynvla_jax.models import layers
from dynvla_jax.policy import vocab as vocab_lib

Params = Any
Cache = tuple[tuple[jax.Array, jax.Array], ...]  # per layer (keys, values) [B H, T, K]

# Width, depth, heads, MLP width. "paper" is an EMU3-8B-sized decoder (Llama-style 8B: 4096 x 32).
VARIANTS: dict[str, dict[str, int]] = {
    "mu": dict(hidden=64, depth=2, num_heads=2, mlp_dim=128),
    "S": dict(hidden=192, depth=4, num_heads=3, mlp_dim=768),
    "M": dict(hidden=256, depth=6, num_heads=4, mlp_dim=1024),
    "B": dict(hidden=768, depth=12, num_heads=12, mlp_dim=3072),
    "paper": dict(hidden=4096, depth=32, num_heads=32, mlp_dim=14336),
}


_check = checks.checker("PolicyConfig")

VISIONS = ("patches", "conv")  # PolicyConfig.vision


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
  """Hyperparameters of the policy. ``vocab_size`` and ``max_len`` come from ``policy.vocab.Vocab``."""

  image_size: tuple[int, int] = (64, 128)  # (H, W) of the camera frames
  patch_size: int = 16  # ViT patch side
  num_frames: int = 2  # O_{t-1}, O_t (paper: the current and the previous frame)
  text_len: int = 11  # instruction words + BOS
  ego_state_dim: int = 5  # (vx, vy, ax, ay, yaw_rate)
  # The ego state is divided by these before its MLP: typical magnitudes of (vx m/s, vy m/s, ax m/s^2,
  # ay m/s^2, yaw rate rad/s) in the world, so every input is O(1).
  ego_scale: tuple[float, ...] = (10.0, 0.5, 2.0, 1.0, 0.3)
  vocab_size: int = 1200  # V
  max_len: int = 44  # L, the target length
  hidden: int = 192
  depth: int = 4
  num_heads: int = 3
  mlp_dim: int = 768
  dtype: str = "float32"  # compute dtype ("bfloat16" on accelerators); params and logits stay float32
  remat: bool = False  # rematerialise blocks in the backward pass
  # Symbol position: add to each target token an embedding of the FAST symbols emitted up to and
  # including it (0 .. num_symbols). FAST decodes only when the BPE ids hold exactly num_symbols DCT
  # symbols, and with BPE at scale 5 / 256 ids an action is ~3.6 ids of ~7 symbols each, so without it
  # the model has to count symbols implicitly (and where it miscounts, the plan does not decode).
  # Without BPE (the `small` preset's FAST) every id is one symbol and the target position already
  # tells the count. The three tables below come from the vocabulary (``policy.vocab.Vocab``), as
  # ``vocab_size`` does.
  symbol_position: bool = False
  # One patch-position table per frame, [F, N, D], instead of a frame embedding [F, D] plus one
  # table [N, D] shared by the frames. The stage-1 encoder learns a table of this shape over
  # [x_t patches, x_{t+1} patches], so a policy initialised from it (``SFTConfig.encoder_init``) needs it
  # to take the encoder's positions over exactly.
  frame_positions: bool = False
  # How the frames become prefix tokens. "patches" (the paper's ViT embedding): each frame's P x P patches
  # through one linear map, F N tokens with frame and position embeddings, so motion must be found by
  # attention between the frames' tokens. "conv": the F frames stacked along the channels (early fusion)
  # through ``layers.ConvStem``'s log2(P) stride-2 3x3 convolutions, N tokens that each see every
  # frame's pixels around their patch (the tokenizer's ``frame_fusion="conv"``).
  vision: str = "patches"
  # An auxiliary head on the final BOS state with this many logits (0: none). It trains the trunk on a
  # side target (``stages.sft``'s BEV occupancy, ``SFTLossConfig.aux_bev``) and is never decoded.
  aux_outputs: int = 0
  fast_offset: int = 0  # global id of FAST id 0
  fast_symbols: tuple[int, ...] = ()  # symbols held by each FAST id
  num_symbols: int = 0  # symbols of one trajectory

  def __post_init__(self):
    h, w = self.image_size
    _check(h % self.patch_size == 0 and w % self.patch_size == 0, "patch_size",
           f"a divisor of both image sides {self.image_size}", self.patch_size)
    for f in ("num_frames", "text_len", "ego_state_dim", "vocab_size", "max_len", "hidden", "depth",
              "num_heads", "mlp_dim"):
      v = getattr(self, f)
      _check(isinstance(v, int) and v >= 1, f, "an int >= 1", v)
    _check(isinstance(self.aux_outputs, int) and self.aux_outputs >= 0, "aux_outputs", "an int >= 0",
           self.aux_outputs)
    _check(self.hidden % self.num_heads == 0, "num_heads", f"a divisor of hidden={self.hidden}",
           self.num_heads)
    _check(len(self.ego_scale) == self.ego_state_dim and all(s > 0 for s in self.ego_scale), "ego_scale",
           f"{self.ego_state_dim} positive floats", self.ego_scale)
    _check(self.dtype in ("float32", "bfloat16"), "dtype", "'float32' or 'bfloat16'", self.dtype)
    _check(self.vision in VISIONS, "vision", f"one of {VISIONS}", self.vision)
    if self.vision == "conv":
      _check(layers.conv_stem_fits(self.patch_size), "patch_size",
             "a power of two >= 2 for vision='conv' (one stride-2 convolution per halving)", self.patch_size)
      _check(not self.frame_positions, "frame_positions", "False for vision='conv' (the frames are fused "
             "into one token per patch location, there is no per-frame table)", self.frame_positions)
    if self.symbol_position and self.fast_symbols:
      _check(self.num_symbols >= 1 and 0 <= self.fast_offset
             and self.fast_offset + len(self.fast_symbols) <= self.vocab_size, "fast_symbols",
             f"the FAST ids' symbol counts inside the vocabulary ({self.vocab_size}) with num_symbols >= 1",
             (self.fast_offset, len(self.fast_symbols), self.num_symbols))

  @property
  def num_patches(self) -> int:
    """Patches per frame, N."""
    return (self.image_size[0] // self.patch_size) * (self.image_size[1] // self.patch_size)

  @property
  def num_image_tokens(self) -> int:
    """Image tokens of the prefix: F N patches, or N fused ones for vision='conv'."""
    return self.num_patches * (1 if self.vision == "conv" else self.num_frames)

  @property
  def prefix_len(self) -> int:
    """P = image tokens + 1 ego token + instruction words + BOS."""
    return self.num_image_tokens + 1 + self.text_len

  @property
  def cache_len(self) -> int:
    """T = P + L: room for the prefix and every target token."""
    return self.prefix_len + self.max_len

  def num_params_estimate(self) -> int:
    """Matmul parameters of the blocks (for FLOP counts): 4 D^2 attention + 2 D F MLP per layer."""
    return self.depth * (4 * self.hidden ** 2 + 2 * self.hidden * self.mlp_dim)


def prefix_lm_mask(prefix_len: int, length: int) -> jax.Array:
  """Bool [length, length]: query i attends key j iff j < prefix_len or j <= i."""
  i = jnp.arange(length)[:, None]
  j = jnp.arange(length)[None, :]
  return (j < prefix_len) | (j <= i)


class CachedAttention(nn.Module):
  """Multi-head attention with a fused QKV projection, an explicit mask and an optional KV cache."""

  num_heads: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, mask: jax.Array, cache: tuple[jax.Array, jax.Array] | None = None,
               index: jax.Array | None = None, query_from: int = 0
               ) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    """x [B, S, D], mask bool broadcastable to [B, S, T] -> (out [B, S, D], (keys, values) [B H, T, K]).

    Without ``cache`` the keys are this call's own (T = S); ``query_from`` (a Python int, no cache)
    keeps only the queries from that position on (out [B, S - query_from, D], mask rows likewise),
    while every position still gives its key and value. With ``cache``, this call's keys / values are
    written into the cache at ``index`` (an int scalar, traced) and the queries attend to the cache.
    The cache is laid out [B H, T, K], batch and heads merged into the one batch dimension of both
    attention matmuls: with [B, T, H, K] XLA transposes the whole cache every decode step (measured:
    7.5 ms per step at batch 32 on CPU, mostly that copy), and with [B, H, T, K] at batch 1 it drops
    the unit batch dimension for the matmul and then copies every layer's cache three times a step
    instead of updating it in place (measured at `small`, batch 1: 0.54 ms per decoded token against
    0.30 ms with [B H, T, K]). The teacher-forced path (no cache) keeps the [B, H, S, T] matmuls.
    """
    b, s, d = x.shape
    k_dim = d // self.num_heads
    qkv = nn.DenseGeneral((3, self.num_heads, k_dim), dtype=self.dtype,
                          kernel_init=nn.initializers.xavier_uniform(), name="qkv")(x)  # [B, S, 3, H, K]
    q, k, v = (jnp.swapaxes(qkv[:, :, j], 1, 2) for j in range(3))  # [B, H, S, K]
    if query_from:
      if cache is not None:
        raise ValueError("CachedAttention: query_from is for the no-cache path; got a cache")
      q, mask = q[:, :, query_from:], mask[..., query_from:, :]
    merge = lambda x: x.reshape((b * self.num_heads,) + x.shape[2:])  # noqa: E731  [B, H, ...] -> [B H, ...]
    if cache is None:
      logits = jnp.einsum("bhsk,bhtk->bhst", q, k)
    else:
      ck, cv = cache
      k = jax.lax.dynamic_update_slice(ck, merge(k).astype(ck.dtype), (0, index, 0))
      v = jax.lax.dynamic_update_slice(cv, merge(v).astype(cv.dtype), (0, index, 0))
      logits = jnp.einsum("nsk,ntk->nst", merge(q), k).reshape(b, self.num_heads, s, -1)
    logits = logits / jnp.sqrt(k_dim).astype(q.dtype)
    logits = jnp.where(mask[:, None] if mask.ndim == 3 else mask, logits.astype(jnp.float32), -1e9)
    probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)  # fp32 softmax whatever the compute dtype
    if cache is None:
      out = jnp.einsum("bhst,bhtk->bhsk", probs, v)
      k, v = merge(k), merge(v)
    else:
      out = jnp.einsum("nst,ntk->nsk", merge(probs), v).reshape(b, self.num_heads, s, k_dim)
    out = jnp.swapaxes(out, 1, 2)  # [B, S, H, K]
    out = nn.DenseGeneral(d, axis=(-2, -1), dtype=self.dtype, kernel_init=nn.initializers.xavier_uniform(),
                          name="out")(out)
    return out, (k, v)


class CachedBlock(nn.Module):
  """Pre-LayerNorm block over ``CachedAttention`` and ``layers.MlpBlock``."""

  num_heads: int
  mlp_dim: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, mask, cache=None, index=None, query_from=0):
    """``CachedAttention``'s arguments; the output keeps the rows from ``query_from`` on."""
    y = nn.LayerNorm(dtype=self.dtype, name="ln1")(x)
    y, kv = CachedAttention(self.num_heads, dtype=self.dtype, name="attn")(y, mask, cache, index, query_from)
    x = x[:, query_from:] + y
    y = nn.LayerNorm(dtype=self.dtype, name="ln2")(x)
    return x + layers.MlpBlock(self.mlp_dim, dtype=self.dtype, name="mlp")(y), kv


class Policy(nn.Module):
  """The prefix-LM policy. Methods: ``__call__`` (teacher forcing), ``prefill`` and ``step`` (decoding)."""

  config: PolicyConfig

  def setup(self):
    c = self.config
    dt = jnp.dtype(c.dtype)
    init = nn.initializers.normal(0.02)
    self.patch_embed = nn.Dense(c.hidden, dtype=dt, name="patch_embed")  # after a stem: its 1x1 projection
    if c.vision == "conv":
      self.vision_stem = layers.ConvStem(c.hidden, c.patch_size, dtype=dt, name="vision_stem")
      self.patch_pos_embedding = self.param("patch_pos_embedding", init, (c.num_patches, c.hidden))
    elif c.frame_positions:
      self.patch_pos_embedding = self.param("patch_pos_embedding", init, (c.num_frames, c.num_patches, c.hidden))
    else:
      self.frame_embedding = self.param("frame_embedding", init, (c.num_frames, c.hidden))
      self.patch_pos_embedding = self.param("patch_pos_embedding", init, (c.num_patches, c.hidden))
    self.token_embed = nn.Embed(c.vocab_size, c.hidden, embedding_init=init, name="token_embed")
    self.text_pos_embedding = self.param("text_pos_embedding", init, (c.text_len, c.hidden))
    self.target_pos_embedding = self.param("target_pos_embedding", init, (c.max_len, c.hidden))
    if c.symbol_position:
      if not c.fast_symbols or c.num_symbols < 1:
        raise ValueError("PolicyConfig.symbol_position: expected the vocabulary's FAST tables (fast_symbols, "
                         f"num_symbols; set by stages.sft.prepare), got {len(c.fast_symbols)} ids and "
                         f"num_symbols={c.num_symbols}")
      self.symbol_embedding = self.param("symbol_embedding", init, (c.num_symbols + 1, c.hidden))
    self.ego_fc1 = nn.Dense(c.hidden, dtype=dt, name="ego_fc1")
    self.ego_fc2 = nn.Dense(c.hidden, dtype=dt, name="ego_fc2")
    # query_from is static under remat (argument 5, counting self as 0; so every call passes it)
    block = nn.remat(CachedBlock, static_argnums=(5,)) if c.remat else CachedBlock
    self.blocks = [block(c.num_heads, c.mlp_dim, dtype=dt, name=f"block{i}") for i in range(c.depth)]
    self.ln_final = nn.LayerNorm(dtype=dt, name="ln_final")
    self.head = nn.Dense(c.vocab_size, dtype=dt, name="head")
    if c.aux_outputs:
      self.aux_head = nn.Dense(c.aux_outputs, dtype=dt, name="aux_head")

  # Embeddings --------------------------------------------------------------------------------------
  def embed_prefix(self, images: jax.Array, text: jax.Array, ego_state: jax.Array) -> jax.Array:
    """images uint8 [B, F, H, W, 3], text global ids [B, text_len] (ending in BOS), ego [B, 5] -> [B, P, D]."""
    c = self.config
    dt = jnp.dtype(c.dtype)
    f = images.shape[1]
    x = images.astype(dt) / 127.5 - 1.0 if images.dtype == jnp.uint8 else images.astype(dt)
    if c.vision == "conv":
      stacked = jnp.moveaxis(x, 1, -2).reshape(x.shape[:1] + x.shape[2:4] + (f * x.shape[-1],))  # [B, H, W, F 3]
      img = self.patch_embed(self.vision_stem(stacked)) + self.patch_pos_embedding.astype(dt)[None]  # [B, N, D]
    else:
      img = self._frame_patches(x)
    ego = ego_state.astype(jnp.float32) / jnp.asarray(c.ego_scale, jnp.float32)
    ego = self.ego_fc2(nn.gelu(self.ego_fc1(ego.astype(dt)), approximate=True))[:, None]  # [B, 1, D]
    txt = self.token_embed(text).astype(dt) + self.text_pos_embedding.astype(dt)[None]
    return jnp.concatenate([img, ego, txt], axis=1)

  def _frame_patches(self, x: jax.Array) -> jax.Array:
    """Frames [B, F, H, W, 3] in [-1, 1] -> the ViT patch tokens [B, F N, D] with their embeddings."""
    c = self.config
    dt = jnp.dtype(c.dtype)
    b, f = x.shape[:2]
    patches = layers.patchify(x.reshape((b * f,) + x.shape[2:]), c.patch_size)  # [B F, N, P P 3]
    img = self.patch_embed(patches).reshape(b, f, c.num_patches, c.hidden)
    if c.frame_positions:
      img = img + self.patch_pos_embedding.astype(dt)[None]
    else:
      img = img + self.frame_embedding.astype(dt)[None, :, None] + self.patch_pos_embedding.astype(dt)[None, None]
    return img.reshape(b, f * c.num_patches, c.hidden)

  def embed_targets(self, tokens: jax.Array, positions: jax.Array, symbols: jax.Array | None = None
                    ) -> jax.Array:
    """Target ids [B, S] at target positions [S] (and, with ``symbol_position``, the FAST symbols
    emitted through each, [B, S]) -> [B, S, D]."""
    c = self.config
    dt = jnp.dtype(c.dtype)
    x = self.token_embed(tokens).astype(dt) + self.target_pos_embedding.astype(dt)[positions][None]
    if c.symbol_position:
      if symbols is None:
        raise ValueError("Policy.step: this policy has symbol_position=True; expected `symbols` (the FAST "
                         "symbols emitted through each token, int [B]), got None")
      x = x + self.symbol_embedding.astype(dt)[jnp.clip(symbols, 0, c.num_symbols)]
    return x

  def symbol_counts(self, tokens: jax.Array) -> jax.Array:
    """FAST symbols held by ids [B, S], summed along S: int32 [B, S] (what ``step`` is given)."""
    c = self.config
    table = jnp.asarray(vocab_lib.symbol_table(c.vocab_size, c.fast_offset, c.fast_symbols))
    return jnp.cumsum(table[tokens], axis=-1)

  def _logits(self, h: jax.Array) -> jax.Array:
    return self.head(self.ln_final(h)).astype(jnp.float32)

  # Teacher forcing ---------------------------------------------------------------------------------
  def aux_logits(self, bos: jax.Array) -> jax.Array:
    """The auxiliary head on the final BOS state [B, D] -> float32 [B, aux_outputs]."""
    return self.aux_head(self.ln_final(bos)).astype(jnp.float32)

  def __call__(self, images: jax.Array, text: jax.Array, ego_state: jax.Array, targets: jax.Array,
               inputs: jax.Array | None = None, with_aux: bool = False) -> Any:
    """Logits [R, L, V] (float32) predicting ``targets`` [R, L] from the prefix and targets[:, :-1].

    The context (``images``, ``text``, ``ego_state``) has B rows and ``targets`` R = B G rows, b-major:
    target row r reads context r // G (G = 1 in SFT; a GRPO group in RFT). ``inputs`` [R, L - 1], when
    given, is fed instead of targets[:, :-1] (e.g. a corrupted copy).

    With G = 1 prefix and targets run as one sequence under the prefix-LM mask. With G > 1 the prefix,
    which never attends to a target, runs as its own stream, once per context (``encode_prefix``), and
    the target rows attend to their context's prefix keys and causally to themselves
    (``decode_targets``): the same prefix-LM, without repeating the prefix for every row of a group.
    Either way the last layer keeps only the queries from BOS on (the BOS output is the one prefix
    output a logit reads). ``with_aux`` (a policy with ``aux_outputs``): return (logits, the auxiliary
    head's logits [B, aux_outputs] on the BOS output).
    """
    c = self.config
    b, (r, length) = images.shape[0], targets.shape
    if inputs is None:
      inputs = targets[:, :-1]
    elif inputs.shape != (r, length - 1):
      raise ValueError(f"Policy: expected inputs of shape {(r, length - 1)} (targets[:, :-1]), got {inputs.shape}")
    if r == b:  # one masked sequence per context (half the program of the two streams: compiles faster)
      p = c.prefix_len
      symbols = self.symbol_counts(inputs) if c.symbol_position else None
      x = jnp.concatenate([self.embed_prefix(images, text, ego_state),
                           self.embed_targets(inputs, jnp.arange(length - 1), symbols)], axis=1)
      mask = prefix_lm_mask(p, x.shape[1])[None]
      for i, blk in enumerate(self.blocks):
        x, _ = blk(x, mask, None, None, p - 1 if i == len(self.blocks) - 1 else 0)
      logits, bos = self._logits(x), x[:, 0]
    else:
      prefix = self.encode_prefix(images, text, ego_state)
      logits, bos = self.decode_targets(prefix, inputs), prefix[0][:, 0]
    if with_aux or (c.aux_outputs and self.is_initializing()):
      if not c.aux_outputs:
        raise ValueError("Policy: with_aux=True needs a policy with aux_outputs >= 1, got aux_outputs=0")
      aux = self.aux_logits(bos)
      return (logits, aux) if with_aux else logits
    return logits

  def encode_prefix(self, images: jax.Array, text: jax.Array, ego_state: jax.Array
                    ) -> tuple[jax.Array, Cache]:
    """The prefix stream of teacher forcing: (the BOS output [B, 1, D], each layer's prefix keys and
    values [B H, P, K]). The prefix never attends to a target, so one pass serves any number of target
    streams (``decode_targets``): the G rows of a GRPO group, or two passes over one row."""
    c = self.config
    p = c.prefix_len
    x, mask, kvs = self.embed_prefix(images, text, ego_state), jnp.ones((1, p, p), bool), []
    for i, blk in enumerate(self.blocks):
      x, kv = blk(x, mask, None, None, p - 1 if i == len(self.blocks) - 1 else 0)
      kvs.append(kv)
    return x, tuple(kvs)

  def decode_targets(self, prefix: tuple[jax.Array, Cache], inputs: jax.Array) -> jax.Array:
    """Teacher-forced target stream over ``encode_prefix``'s output for B contexts: inputs [R, S]
    (y_0 .. y_{S-1}; R = B G rows, b-major) -> logits [R, S + 1, V] predicting y_0 .. y_S. The rows
    attend to their context's prefix keys and causally to themselves (``CachedAttention``'s cache
    path); S may be shorter than L - 1 (the first S + 1 logits of the full pass)."""
    c = self.config
    bos, kvs = prefix
    b, (r, s) = bos.shape[0], inputs.shape
    if r % b:
      raise ValueError(f"Policy: expected a multiple of the {b} contexts as target rows (G rows per "
                       f"context, b-major), got {r}")
    g, p, h = r // b, c.prefix_len, c.num_heads
    symbols = self.symbol_counts(inputs) if c.symbol_position else None
    xt = self.embed_targets(inputs, jnp.arange(s), symbols)  # [R, S, D]
    mask = prefix_lm_mask(p, p + s)[None, p:]  # [1, S, P + S]

    def group_cache(a: jax.Array) -> jax.Array:  # prefix keys [B H, P, K] -> every row's cache [R H, P + S, K]
      a = jnp.repeat(a.reshape((b, h) + a.shape[1:]), g, axis=0).reshape((r * h,) + a.shape[1:])
      return jnp.pad(a, ((0, 0), (0, s), (0, 0)))

    for blk, kv in zip(self.blocks, kvs):
      xt, _ = blk(xt, mask, tuple(group_cache(a) for a in kv), p, 0)
    return self._logits(jnp.concatenate([jnp.repeat(bos, g, axis=0), xt], axis=1))  # BOS predicts y_0

  # Decoding ----------------------------------------------------------------------------------------
  def prefill(self, images: jax.Array, text: jax.Array, ego_state: jax.Array) -> tuple[jax.Array, Cache]:
    """Run the prefix once (``encode_prefix``): (logits [B, V] for y_0, each layer's cache [B H, T, K]
    with the keys/values of positions 0 .. P-1 and room for the targets after them)."""
    bos, kvs = self.encode_prefix(images, text, ego_state)
    pad = ((0, 0), (0, self.config.max_len), (0, 0))
    return self._logits(bos[:, 0]), tuple((jnp.pad(k, pad), jnp.pad(v, pad)) for k, v in kvs)

  def step(self, token: jax.Array, position: jax.Array, cache: Cache, symbols: jax.Array | None = None
           ) -> tuple[jax.Array, Cache]:
    """Feed y_position (ids [B]; ``symbols`` [B] the FAST symbols emitted through it, needed with
    ``symbol_position``) -> (logits [B, V] for y_{position+1}, the updated cache)."""
    c = self.config
    index = c.prefix_len + position
    x = self.embed_targets(token[:, None], jnp.reshape(position, (1,)),
                           None if symbols is None else symbols[:, None])
    mask = (jnp.arange(c.cache_len) <= index)[None, None]  # [1, 1, T]
    new_cache = []
    for blk, kv in zip(self.blocks, cache):
      x, kv = blk(x, mask, kv, index, 0)
      new_cache.append(kv)
    return self._logits(x[:, 0]), tuple(new_cache)


def dummy_inputs(config: PolicyConfig, batch: int = 1) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
  """Zero inputs of the right shapes for ``init`` / ``eval_shape``."""
  h, w = config.image_size
  return (jnp.zeros((batch, config.num_frames, h, w, 3), jnp.uint8),
          jnp.zeros((batch, config.text_len), jnp.int32),
          jnp.zeros((batch, config.ego_state_dim), jnp.float32),
          jnp.zeros((batch, config.max_len), jnp.int32))


def init(config: PolicyConfig, rng: jax.Array) -> Params:
  """Fresh parameters (traceable: the train loop calls it under jit / eval_shape)."""
  return Policy(config).init(rng, *dummy_inputs(config))["params"]


# ``init`` as one compiled program (the config static), for callers outside a trace: run op by op,
# Flax's init compiles each of the forward pass's ~190 kernels on its own.
init_jit = jax.jit(init, static_argnums=0)


def abstract_params(config: PolicyConfig) -> Params:
  return jax.eval_shape(lambda: init(config, jax.random.key(0)))
