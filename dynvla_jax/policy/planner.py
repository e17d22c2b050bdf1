"""The planner: ``plan(observation) -> trajectory``, the one object evaluation and closed loop call.

A ``Planner`` binds trained policy params, the vocabulary layout, the FAST decode tables and a
``DecodeConfig`` into one jit-compiled function: context -> KV-cache generation -> format check
(``Vocab.parse``) -> FAST decode in JAX (``actions.fast_jax``). Nothing in it raises on a bad model
output: a sequence that breaks the format, or whose FAST ids do not decode, gets ``valid = False``
and a fallback trajectory, which the PDM Score then scores like any other plan:

  * ``"stand_still"`` (the default): all zeros, stay at the current pose, which is what FAST's own
    decoder returns on a decode error. From speed this is an instant stop, which the PDM comfort term
    penalises, so an invalid sequence costs the planner.
  * ``"brake"``: a comfortable stop straight ahead, constant deceleration ``BRAKE_DECEL`` from the
    current speed, what a vehicle does when its planner fails. Beware when comparing planners: on
    the world's `small` test split this plan *alone* scores PDMS 78.9 (NC 97.8, EP 57.1; stand
    still: 58.8), more than the learned planners, so it turns invalid sequences into good scores
    (SFT Dynamics CoT, 11% invalid: 77.3 with "brake" vs 76.6 with "stand_still").

``relaxed_fast``: FAST ids whose tokens hold too many or too few symbols are cut or zero-padded to a
full plan (``fast_jax.decode(..., relaxed=True)``, openpi's pi0-FAST decoding) instead of being invalid;
``Plan.fast_exact`` still says which rows held exactly the right count.

``DecodeConfig.expected_channels`` (the expected readout, not in the paper): the DCT coefficients of
the named channels are the model's expected coefficient at their position (``Generation.action_mean``)
instead of the chosen id's rounded one, so a plan can fall between FAST's rounding steps (at scale 5
one step of the heading channel's DC coefficient turns the 4 s heading by 0.19 rad). The ids, and
so the format check, the validity and the next tokens, are those chosen. Needs FAST without BPE, where
id i is the symbol i; ``redecode`` has no distributions and reads the chosen ids.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dynvla_jax.actions import fast_jax
from dynvla_jax.metrics import baselines
from dynvla_jax.models import policy as policy_lib
from dynvla_jax.policy import decoding
from dynvla_jax.policy import vocab as vocab_lib
from dynvla_jax.world.config import TRAJ_LEN

FALLBACKS: tuple[str, ...] = ("brake", "stand_still")
BRAKE_DECEL = baselines.BRAKE_DECEL  # m/s^2: within the PDM comfort bound on deceleration (4.05 m/s^2)


def fallback_plan(ego_state: jax.Array, kind: str) -> jax.Array:
  """The plan [..., 8, 3] that replaces an invalid sequence (see the module docstring)."""
  if kind not in FALLBACKS:
    raise ValueError(f"fallback: expected one of {FALLBACKS}, got {kind!r}")
  if kind == "stand_still":
    return jnp.zeros(ego_state.shape[:-1] + (TRAJ_LEN, 3), jnp.float32)
  return baselines.constant_brake(jnp.asarray(ego_state, jnp.float32), BRAKE_DECEL)


@struct.dataclass
class Observation:
  """What the policy reads at time t (c_t in the paper)."""

  images: Any  # uint8 [B, 2, H, W, 3]  O_{t-1}, O_t
  instruction: Any  # int32 [B, L_words] world word ids (world.text), 0-padded
  ego_state: Any  # float32 [B, 5]     (vx, vy, ax, ay, yaw_rate)

  @classmethod
  def from_sample(cls, sample: Any) -> "Observation":
    """The context of a (batched) world ``Sample``: image frames 0 and 1 are O_{t-1} and O_t."""
    return cls(images=np.asarray(sample.images)[:, :2], instruction=np.asarray(sample.instruction, np.int32),
               ego_state=np.asarray(sample.ego_state, np.float32))


def text_ids(vocab: vocab_lib.Vocab, instruction: jax.Array) -> jax.Array:
  """World word ids [B, W] -> policy ids [B, W + 1]: words shifted into the word range, then BOS."""
  words = jnp.asarray(instruction, jnp.int32) + vocab.word_offset
  bos = jnp.full(words.shape[:-1] + (1,), vocab_lib.BOS, jnp.int32)
  return jnp.concatenate([words, bos], axis=-1)


@struct.dataclass
class Plan:
  """The planner's output (leading dims [B], or [B, G] for groups)."""

  trajectory: Any  # float32 [..., 8, 3] decoded plan, or the fallback (zeros) where invalid
  valid: Any  # bool [...] well-formed sequence whose FAST ids decode
  valid_format: Any  # bool [...] the format alone
  fast_exact: Any  # bool [...] the FAST ids hold exactly 8 * D symbols (always true where valid, unless relaxed)
  tokens: Any  # int32 [..., L]
  logps: Any  # float32 [..., L]
  length: Any  # int32 [...]
  dynamics: Any  # int32 [..., K * 8] the predicted dynamics tokens (tokenizer ids)


def check_expected_readout(vocab: vocab_lib.Vocab, tables: fast_jax.FastDecodeTables,
                           channels: tuple[int, ...], what: str = "DecodeConfig.expected_channels") -> None:
  """ValueError unless ``channels`` can be read out from the distribution over the ids (expectations,
  or the forward quantile, ``what``): FAST without BPE, channels < D."""
  if not channels:
    return
  if any(c >= tables.dims for c in channels):
    raise ValueError(f"{what}: expected channels in [0, {tables.dims}) of the FAST tokenizer, got {channels}")
  sym = np.asarray(tables.token_sym)
  one = (vocab.num_actions == tables.num_tokens and vocab.action_cap >= tables.num_symbols
         and np.all(np.asarray(tables.token_len) == 1)
         and np.array_equal(sym[:, 0], np.arange(tables.num_tokens)))
  if not one:
    raise ValueError(f"{what}: this readout needs FAST without BPE (one symbol per id, id i = symbol i; "
                     "fast.bpe=false), but this policy's FAST ids merge symbols; turn it off")


def decode_plan(vocab: vocab_lib.Vocab, tables: fast_jax.FastDecodeTables, gen: decoding.Generation,
                ego_state: jax.Array | None = None, fallback: str = "stand_still", relaxed: bool = False,
                expected_channels: tuple[int, ...] = ()) -> Plan:
  """Format check + FAST decode of generated sequences (traceable, any leading dims).

  Invalid rows get ``fallback_plan(ego_state, fallback)``; ``ego_state`` [B, 5] (leading dim of the
  batch) is needed for "brake". ``relaxed`` and ``expected_channels`` (which needs ``gen.action_mean``
  and ``check_expected_readout``): see the module docstring.
  """
  lead = gen.tokens.shape[:-1]
  parsed = vocab.parse(gen.tokens)
  flat = lambda x: x.reshape((-1,) + x.shape[len(lead):])  # noqa: E731
  ids, lengths = flat(parsed["actions"]), flat(parsed["num_actions"])
  traj, ok = fast_jax.decode(tables, ids, lengths, relaxed)
  if expected_channels:
    if gen.action_mean is None:
      raise ValueError("decode_plan: expected_channels needs Generation.action_mean (a sequence generated "
                       "under DecodeConfig.expected_channels)")
    n = tables.num_symbols
    # Without BPE the i-th action id after BOA is symbol i of the plan; a row holding fewer ids (only
    # when relaxed) keeps its decoded plan.
    chosen = jnp.clip(ids[:, :n], 0, tables.num_tokens - 1).astype(jnp.float32)
    means = flat(gen.action_mean)[:, vocab.action_start:vocab.action_start + n]
    soft = np.isin(np.arange(n) % tables.dims, expected_channels)
    expected = fast_jax.dequantize(tables, jnp.where(soft[None], means, chosen))
    full = ok & (lengths >= n)
    traj = jnp.where(full[:, None, None], expected, traj)
  exact = (fast_jax.symbol_counts(tables, ids, lengths) == tables.num_symbols).reshape(lead)
  traj, ok = traj.reshape(lead + traj.shape[1:]), ok.reshape(lead)
  valid = parsed["valid_format"] & ok
  if fallback == "stand_still" or ego_state is None:
    if fallback != "stand_still":
      raise ValueError(f"decode_plan: fallback {fallback!r} needs the ego state")
    backup = jnp.zeros_like(traj)
  else:
    backup = fallback_plan(ego_state, fallback).reshape((ego_state.shape[0],) + (1,) * (len(lead) - 1)
                                                        + (TRAJ_LEN, 3))
  traj = jnp.where(valid[..., None, None], traj, backup)
  return Plan(trajectory=traj, valid=valid, valid_format=parsed["valid_format"], fast_exact=exact,
              tokens=gen.tokens, logps=gen.logps, length=gen.length, dynamics=parsed["dynamics"])


@dataclasses.dataclass
class Planner:
  """A trained policy as ``plan(observation) -> Plan`` (numpy in, numpy out)."""

  config: policy_lib.PolicyConfig
  params: Any
  vocab: vocab_lib.Vocab
  tables: fast_jax.FastDecodeTables
  decode: decoding.DecodeConfig = decoding.DecodeConfig()
  fallback: str = "stand_still"  # plan for invalid sequences: one of FALLBACKS
  relaxed_fast: bool = False  # cut / zero-pad a wrong FAST symbol count (see the module docstring)

  def __post_init__(self):
    if self.fallback not in FALLBACKS:
      raise ValueError(f"Planner.fallback: expected one of {FALLBACKS}, got {self.fallback!r}")
    check_expected_readout(self.vocab, self.tables, self.decode.expected_channels)
    if self.decode.forward_quantile:
      check_expected_readout(self.vocab, self.tables, (0,), "DecodeConfig.forward_quantile")

  def check(self, obs: Observation) -> None:
    c = self.config
    h, w = c.image_size
    imgs = np.asarray(obs.images)
    if imgs.ndim != 5 or imgs.shape[1:] != (c.num_frames, h, w, 3) or imgs.dtype != np.uint8:
      raise ValueError(f"observation.images: expected uint8 [B, {c.num_frames}, {h}, {w}, 3], got "
                       f"{imgs.dtype} {list(imgs.shape)}")
    b = imgs.shape[0]
    ins = np.asarray(obs.instruction)
    if ins.shape != (b, c.text_len - 1):
      raise ValueError(f"observation.instruction: expected [{b}, {c.text_len - 1}], got {list(ins.shape)}")
    if ins.size and (ins.min() < 0 or ins.max() >= self.vocab.num_words):
      raise ValueError(f"observation.instruction: expected word ids in [0, {self.vocab.num_words}), got "
                       f"[{ins.min()}, {ins.max()}]")
    ego = np.asarray(obs.ego_state)
    if ego.shape != (b, c.ego_state_dim):
      raise ValueError(f"observation.ego_state: expected [{b}, {c.ego_state_dim}], got {list(ego.shape)}")

  def plan(self, obs: Observation, key: jax.Array | None = None, prefix: Any = None) -> Plan:
    """Plans for a batch of observations (greedy unless ``decode.temperature`` > 0).

    ``prefix`` (int ids [B, P], optional): each sequence begins with these ids instead of the model's
    choice and is decoded on from them, e.g. a given CoT (``cot_prefix``).
    """
    self.check(obs)
    key = jax.random.key(0) if key is None else key
    if prefix is not None:
      prefix = np.asarray(prefix)
      b = np.asarray(obs.images).shape[0]
      if (prefix.ndim != 2 or prefix.shape[0] != b or not 1 <= prefix.shape[1] <= self.vocab.max_len
          or not np.issubdtype(prefix.dtype, np.integer)):
        raise ValueError(f"Planner.plan: prefix expected int ids [{b}, P] with 1 <= P <= {self.vocab.max_len}, "
                         f"got {prefix.dtype} {list(prefix.shape)}")
      if prefix.min() < 0 or prefix.max() >= self.vocab.size:
        raise ValueError(f"Planner.plan: prefix ids expected in [0, {self.vocab.size}), got "
                         f"[{prefix.min()}, {prefix.max()}]")
      prefix = jnp.asarray(prefix, jnp.int32)
    out = _plan_jit(self.config, self.vocab, self.decode, self.fallback, self.relaxed_fast, self.params,
                    self.tables,
                    jnp.asarray(obs.images), jnp.asarray(obs.instruction, jnp.int32),
                    jnp.asarray(obs.ego_state, jnp.float32), key, prefix)
    return jax.device_get(out)

  def __call__(self, obs: Observation, key: jax.Array | None = None) -> np.ndarray:
    return self.plan(obs, key).trajectory

  def redecode(self, tokens: Any, ego_state: Any) -> Plan:
    """Plans of already generated ids [B, L] (e.g. another planner's ``Plan.tokens``) under this planner's
    format check, FAST decoding and fallback, without running the model; log-probs are zeros."""
    tokens = np.asarray(tokens)
    if tokens.ndim != 2 or tokens.shape[1] != self.vocab.max_len or not np.issubdtype(tokens.dtype, np.integer):
      raise ValueError(f"Planner.redecode: expected int ids [B, {self.vocab.max_len}], got {tokens.dtype} "
                       f"{list(tokens.shape)}")
    return jax.device_get(_decode_jit(self.vocab, self.fallback, self.relaxed_fast, self.tables,
                                      jnp.asarray(tokens, jnp.int32), jnp.asarray(ego_state, jnp.float32)))


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 4))
def _plan_jit(config, vocab, decode, fallback, relaxed, params, tables, images, instruction, ego_state, key,
              prefix=None):
  model = policy_lib.Policy(config)
  gen = decoding.generate(model, params, vocab, images, text_ids(vocab, instruction), ego_state, key, decode,
                          prefix)
  return decode_plan(vocab, tables, gen, ego_state, fallback, relaxed, decode.expected_channels)


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _decode_jit(vocab, fallback, relaxed, tables, tokens, ego_state):
  gen = decoding.Generation(tokens=tokens, logps=jnp.zeros(tokens.shape, jnp.float32),
                            length=decoding.sequence_length(tokens))
  return decode_plan(vocab, tables, gen, ego_state, fallback, relaxed)
