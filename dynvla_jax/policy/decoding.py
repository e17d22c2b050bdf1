"""Autoregressive generation for the policy: KV-cache decoding in one compiled loop (DynVLA Sec. 3.2).

``generate`` prefills the context once (``Policy.prefill``), then emits one token per iteration of a
``lax.while_loop`` (``Policy.step`` writes that token's keys / values into a fixed-size cache) until
every sequence has produced EOA or ``vocab.max_len`` tokens. Greedy (temperature 0) or sampling with
temperature, top-k and top-p; optional constrained decoding masks every id the format does not allow
at that position (``Vocab.allowed_next``, including the exact FAST symbol count, so a constrained
sequence always decodes).

``generate_group`` draws G samples per context for GRPO: the prefill runs once per context, its cache
is shared by the group, and the token choice is ``jax.vmap``-ed over the G keys inside one decode loop
(vmapping the whole loop instead would batch its counter, turning every in-place cache update into a
scatter: measured 1.1x over a Python loop over G, against 4x+ this way).
``generate_recompute`` is the reference without a cache (the whole sequence re-run for every token):
the KV-cache decoder must equal it token for token under greedy decoding (tested), and the benchmark
measures the speed-up.

Log-probs: ``logps[b, i]`` is log pi(y_i | prefix, y_<i) under the model's own distribution
(temperature 1, no mask), i.e. exactly what a training step recomputes from the same params, which is
what GRPO's importance ratio needs. Tokens after EOA are PAD with log-prob 0.

Action means (only under ``DecodeConfig.expected_channels``, else ``None``): ``action_mean[b, i]`` is
the mean FAST id index (``id - vocab.action_offset``) under the same distribution renormalised over the
action ids, whatever token was chosen there. Without BPE the index is the rounded DCT coefficient
(``fast_jax.decode``), so this is the model's expected coefficient at that position, what the expected
readout (``planner.decode_plan``) plans with.

The risk-averse readout (``DecodeConfig.forward_quantile``, greedy only): the first action id is the
q-quantile of the model's distribution over the action ids (``action_quantile``) instead of its argmax;
the log-prob is still the model's, and decoding goes on from that id.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dynvla_jax.models import policy as policy_lib
from dynvla_jax.policy import vocab as vocab_lib

NEG_INF = -1e9


@dataclasses.dataclass(frozen=True)
class DecodeConfig:
  """How tokens are chosen."""

  temperature: float = 0.0  # 0 = greedy (argmax); > 0 samples from softmax(logits / temperature)
  top_k: int = 0  # keep the k most likely ids before sampling (0 = all)
  top_p: float = 1.0  # nucleus: keep the smallest set of ids whose probability reaches top_p
  constrained: bool = False  # mask the ids the format does not admit at each position
  # The temperature of the positions before the first action (BOD, the CoT, EOD, BOA); None: ``temperature``.
  # top-k / top-p apply to both segments.
  cot_temperature: float | None = None
  # FAST channels (0 forward, 1 lateral, 2 heading of the ego-frame pose deltas) whose DCT coefficients
  # the plan takes from the model's expected coefficient (``Generation.action_mean``) instead of the
  # chosen id; the ids, the log-probs and the format check are unchanged. Needs FAST without BPE (one
  # symbol per id, ``Planner`` checks). () = every coefficient is the chosen id's.
  expected_channels: tuple[int, ...] = ()
  # The risk-averse readout of the plan's speed (not in the paper): the first action id, FAST's DC
  # coefficient of the forward channel (the plan's mean speed), is the ``forward_quantile``-quantile of
  # the model's distribution over the action ids instead of its argmax: the slowest id below which the
  # model puts at most that much mass. Under a cost that punishes running long (a collision zeroes
  # PDMS) far more than falling short (progress only), a low quantile of the belief is the Bayes
  # decision (the pinball loss). Greedy decoding only; needs FAST without BPE (``Planner`` checks).
  # 0 = off (the argmax).
  forward_quantile: float = 0.0

  def __post_init__(self):
    if not 0.0 <= self.temperature <= 10.0:
      raise ValueError(f"DecodeConfig.temperature: expected a float in [0, 10], got {self.temperature!r}")
    if self.cot_temperature is not None and not 0.0 <= self.cot_temperature <= 10.0:
      raise ValueError(f"DecodeConfig.cot_temperature: expected None or a float in [0, 10], got "
                       f"{self.cot_temperature!r}")
    if not isinstance(self.top_k, int) or self.top_k < 0:
      raise ValueError(f"DecodeConfig.top_k: expected an int >= 0, got {self.top_k!r}")
    if not 0.0 < self.top_p <= 1.0:
      raise ValueError(f"DecodeConfig.top_p: expected a float in (0, 1], got {self.top_p!r}")
    if not 0.0 <= self.forward_quantile < 1.0:
      raise ValueError(f"DecodeConfig.forward_quantile: expected a float in [0, 1) (0 = off), got "
                       f"{self.forward_quantile!r}")
    if self.forward_quantile and self.temperature != 0.0:
      raise ValueError(f"DecodeConfig.forward_quantile={self.forward_quantile}: a readout of greedy decoding, "
                       f"expected temperature 0, got {self.temperature}")
    ch = self.expected_channels
    if (not isinstance(ch, tuple) or not all(isinstance(c, int) and c >= 0 for c in ch)
        or len(set(ch)) != len(ch)):
      raise ValueError(f"DecodeConfig.expected_channels: expected a tuple of distinct channel indices >= 0, "
                       f"got {ch!r}")


@struct.dataclass
class Generation:
  """Generated sequences (leading dims [B] or [B, G])."""

  tokens: jax.Array  # int32 [..., L] y, PAD after EOA
  logps: jax.Array  # float32 [..., L] log pi(y_i | ...), 0 after EOA
  length: jax.Array  # int32 [...] tokens up to and including EOA (L if none)
  # float32 [..., L] mean action-id index under pi(. | ...) over the action ids (module doc), 0 after
  # EOA; None unless generated under ``expected_channels`` (and for ids given, ``Planner.redecode``).
  action_mean: jax.Array | None = None


def choose(logits: jax.Array, key: jax.Array, config: DecodeConfig) -> jax.Array:
  """One id per row of logits [B, V] (already masked) by ``config``'s rule."""
  if config.temperature == 0.0:
    return jnp.argmax(logits, axis=-1).astype(jnp.int32)
  logits = logits / config.temperature
  if config.top_k:
    kth = jax.lax.top_k(logits, config.top_k)[0][:, -1:]
    logits = jnp.where(logits < kth, NEG_INF, logits)
  if config.top_p < 1.0:
    order = jnp.argsort(-logits, axis=-1)
    sorted_logits = jnp.take_along_axis(logits, order, axis=-1)
    probs = jax.nn.softmax(sorted_logits, axis=-1)
    before = jnp.cumsum(probs, axis=-1) - probs  # mass of strictly more likely ids
    keep_sorted = before < config.top_p  # always keeps the most likely id
    keep = jnp.zeros_like(keep_sorted).at[jnp.arange(logits.shape[0])[:, None], order].set(keep_sorted)
    logits = jnp.where(keep, logits, NEG_INF)
  return jax.random.categorical(key, logits, axis=-1).astype(jnp.int32)


def action_mean(logp_all: jax.Array, vocab: vocab_lib.Vocab) -> jax.Array:
  """Mean action-id index [...] under log-probs [..., V] renormalised over the action ids."""
  lp = jax.lax.dynamic_slice_in_dim(logp_all, vocab.action_offset, vocab.num_actions, axis=-1)
  p = jax.nn.softmax(lp, axis=-1)
  return jnp.sum(p * jnp.arange(vocab.num_actions, dtype=p.dtype), axis=-1)


def action_quantile(logits: jax.Array, vocab: vocab_lib.Vocab, q: float) -> jax.Array:
  """The global id [...] of the ``q``-quantile of logits [..., V] renormalised over the action ids: the
  lowest action id whose cumulative probability reaches q (without BPE, ids are ordered symbols)."""
  lg = jax.lax.dynamic_slice_in_dim(logits, vocab.action_offset, vocab.num_actions, axis=-1)
  cdf = jnp.cumsum(jax.nn.softmax(lg, axis=-1), axis=-1)
  return (vocab.action_offset + jnp.argmax(cdf >= q, axis=-1)).astype(jnp.int32)


def _select(logits, position, remaining, done, key, vocab, config, prefix=None):
  """The next token of every row, its model log-prob, its action mean and the updated bookkeeping.

  ``prefix`` [N, P] (optional): at positions < P the token is ``prefix[:, position]`` instead of the
  model's choice (its log-prob is still the model's).
  """
  logp_all = jax.nn.log_softmax(logits, axis=-1)
  masked = logits
  if config.constrained:
    masked = jnp.where(vocab.allowed_next(position, remaining), logits, NEG_INF)
  token = choose(masked, key, config)
  if config.forward_quantile:
    token = jnp.where(position == vocab.action_start, action_quantile(masked, vocab, config.forward_quantile),
                      token)
  if config.cot_temperature is not None and config.cot_temperature != config.temperature:
    cot_token = choose(masked, key, dataclasses.replace(config, temperature=config.cot_temperature))
    token = jnp.where(position < vocab.action_start, cot_token, token)
  if prefix is not None:
    given = prefix[:, jnp.minimum(position, prefix.shape[1] - 1)]
    token = jnp.where(position < prefix.shape[1], given, token)
  token = jnp.where(done, vocab_lib.PAD, token)
  logp = jnp.where(done, 0.0, jnp.take_along_axis(logp_all, token[:, None], axis=-1)[:, 0])
  # The mean costs a softmax over the action ids per step: only when a plan reads it.
  mean = (jnp.where(done, 0.0, action_mean(logp_all, vocab)) if config.expected_channels
          else jnp.zeros_like(logp))
  symbols = jnp.asarray(vocab.symbols_per_id())[token]
  remaining = remaining - jnp.where(done, 0, symbols)
  return token, logp, mean, remaining, done | (token == vocab_lib.EOA)


def decode_from_cache(model: policy_lib.Policy, params: Any, vocab: vocab_lib.Vocab, logits: jax.Array,
                      cache: policy_lib.Cache, key: jax.Array, config: DecodeConfig,
                      group: int | None = None, prefix: jax.Array | None = None) -> Generation:
  """The decode loop from prefill outputs (logits [N, V] for y_0 and the cache): traceable.

  ``group=None``: N = B rows drawn with ``key``. ``group=G``: N = G * B rows, group-member-major, and
  ``key`` holds G keys; member g's rows are drawn with keys[g] exactly as ``generate`` draws them
  with that key alone (the token choice is vmapped over the group), while the loop counter and the
  cache index stay scalars for every row, so the cache is updated in place.
  ``prefix`` (int32 [N, P], ``group=None`` only): the first P tokens are these instead of the model's
  choice, and decoding goes on from them (teacher-forced beginning, e.g. a given CoT).
  """
  n = logits.shape[0]
  length = vocab.max_len
  if prefix is not None:
    if group is not None:
      raise ValueError("decode_from_cache: a prefix is for group=None decoding")
    if prefix.ndim != 2 or prefix.shape[0] != n or not 1 <= prefix.shape[1] <= length:
      raise ValueError(f"decode_from_cache: prefix expected int [{n}, P] with 1 <= P <= {length}, got "
                       f"{list(prefix.shape)}")
    prefix = prefix.astype(jnp.int32)

  def select(logits, i, remaining, done):
    if group is None:
      return _select(logits, i, remaining, done, jax.random.fold_in(key, i), vocab, config, prefix)
    split = lambda x: x.reshape((group, n // group) + x.shape[1:])  # noqa: E731
    out = jax.vmap(lambda lg, r, d, k: _select(lg, i, r, d, jax.random.fold_in(k, i), vocab, config))(
        split(logits), split(remaining), split(done), key)
    return tuple(x.reshape((n,) + x.shape[2:]) for x in out)

  def cond(carry):
    i, _, _, _, _, _, done, _ = carry
    return (i < length) & ~jnp.all(done)

  def body(carry):
    i, logits, cache, tokens, logps, means, done, remaining = carry
    token, logp, mean, remaining, done = select(logits, i, remaining, done)
    tokens = jax.lax.dynamic_update_slice(tokens, token[:, None], (0, i))
    logps = jax.lax.dynamic_update_slice(logps, logp[:, None], (0, i))
    means = jax.lax.dynamic_update_slice(means, mean[:, None], (0, i))
    logits, cache = model.apply({"params": params}, token, i, cache, vocab.num_symbols - remaining,
                                method=policy_lib.Policy.step)
    return i + 1, logits, cache, tokens, logps, means, done, remaining

  carry = (jnp.zeros((), jnp.int32), logits, cache, jnp.full((n, length), vocab_lib.PAD, jnp.int32),
           jnp.zeros((n, length), jnp.float32), jnp.zeros((n, length), jnp.float32), jnp.zeros(n, bool),
           jnp.full(n, vocab.num_symbols, jnp.int32))
  _, _, _, tokens, logps, means, _, _ = jax.lax.while_loop(cond, body, carry)
  return Generation(tokens=tokens, logps=logps, length=sequence_length(tokens),
                    action_mean=means if config.expected_channels else None)


def sequence_length(tokens: jax.Array) -> jax.Array:
  """Tokens up to and including the first EOA (L if there is none)."""
  is_eoa = tokens == vocab_lib.EOA
  first = jnp.argmax(is_eoa, axis=-1)
  return jnp.where(jnp.any(is_eoa, axis=-1), first + 1, tokens.shape[-1]).astype(jnp.int32)


def generate(model: policy_lib.Policy, params: Any, vocab: vocab_lib.Vocab, images: jax.Array,
             text: jax.Array, ego_state: jax.Array, key: jax.Array, config: DecodeConfig,
             prefix: jax.Array | None = None) -> Generation:
  """KV-cache decoding for a batch of contexts -> ``Generation`` [B, L] (traceable; jit the caller).

  ``prefix`` [B, P]: the sequences begin with these ids (see ``decode_from_cache``).
  """
  logits, cache = model.apply({"params": params}, images, text, ego_state, method=policy_lib.Policy.prefill)
  return decode_from_cache(model, params, vocab, logits, cache, key, config, prefix=prefix)


def generate_group(model: policy_lib.Policy, params: Any, vocab: vocab_lib.Vocab, images: jax.Array,
                   text: jax.Array, ego_state: jax.Array, keys: jax.Array, config: DecodeConfig
                   ) -> Generation:
  """G samples per context (keys [G]) -> ``Generation`` [B, G, L], equal to G ``generate`` calls.

  The prefill runs once per context; its cache is shared by the G members (tiled along the batch),
  and the token choice is vmapped over the G keys inside one decode loop.
  """
  g = keys.shape[0]
  logits, cache = model.apply({"params": params}, images, text, ego_state, method=policy_lib.Policy.prefill)
  tile = lambda x: jnp.concatenate([x] * g, axis=0)  # noqa: E731  [B, ...] -> [G B, ...], member-major
  out = decode_from_cache(model, params, vocab, tile(logits), jax.tree.map(tile, cache), keys, config,
                          group=g)
  b = images.shape[0]
  return jax.tree.map(lambda x: jnp.moveaxis(x.reshape((g, b) + x.shape[1:]), 0, 1), out)  # [B, G, ...]


def generate_recompute(model: policy_lib.Policy, params: Any, vocab: vocab_lib.Vocab, images: jax.Array,
                       text: jax.Array, ego_state: jax.Array, key: jax.Array, config: DecodeConfig
                       ) -> Generation:
  """The no-cache reference: re-run the whole (prefix + targets) sequence for every new token."""
  b = images.shape[0]
  length = vocab.max_len

  def cond(carry):
    i, _, _, _, done, _ = carry
    return (i < length) & ~jnp.all(done)

  def body(carry):
    i, tokens, logps, means, done, remaining = carry
    logits = model.apply({"params": params}, images, text, ego_state, tokens)  # [B, L, V]
    logits_i = jax.lax.dynamic_index_in_dim(logits, i, axis=1, keepdims=False)
    token, logp, mean, remaining, done = _select(logits_i, i, remaining, done, jax.random.fold_in(key, i),
                                                 vocab, config)
    tokens = jax.lax.dynamic_update_slice(tokens, token[:, None], (0, i))
    logps = jax.lax.dynamic_update_slice(logps, logp[:, None], (0, i))
    means = jax.lax.dynamic_update_slice(means, mean[:, None], (0, i))
    return i + 1, tokens, logps, means, done, remaining

  carry = (jnp.zeros((), jnp.int32), jnp.full((b, length), vocab_lib.PAD, jnp.int32),
           jnp.zeros((b, length), jnp.float32), jnp.zeros((b, length), jnp.float32), jnp.zeros(b, bool),
           jnp.full(b, vocab.num_symbols, jnp.int32))
  _, tokens, logps, means, _, _ = jax.lax.while_loop(cond, body, carry)
  return Generation(tokens=tokens, logps=logps, length=sequence_length(tokens),
                    action_mean=means if config.expected_channels else None)


def sequence_logps(model: policy_lib.Policy, params: Any, images: jax.Array, text: jax.Array,
                   ego_state: jax.Array, tokens: jax.Array) -> jax.Array:
  """Teacher-forced log pi(y_i | ...) [R, L] of given sequences (what GRPO's ratio recomputes).

  ``tokens`` has R = B G rows for the B contexts, b-major (``Policy.__call__``: a group shares its prefix).
  """
  logits = model.apply({"params": params}, images, text, ego_state, tokens)
  logp = jax.nn.log_softmax(logits, axis=-1)
  return jnp.take_along_axis(logp, tokens[..., None], axis=-1)[..., 0]
