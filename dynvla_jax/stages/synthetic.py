"""A preset's SFT data and task on random arrays of its shapes, for benchmarks and device checks that
time a train step without generating the world (``experiments.gpu_check``, ``benchmarks.host_malloc``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from dynvla_jax.actions import fast, synthetic
from dynvla_jax.models import dynamics_tokenizer as dt
from dynvla_jax.policy import vocab as vocab_lib
from dynvla_jax.stages import sft
from dynvla_jax.stages import tokenizer as tok_stage
from dynvla_jax.world import text


def policy_setup(preset: str, bf16: bool = False, **overrides: Any) -> tuple[Any, Any, Any, Any]:
  """SFT config (``preset`` with ``overrides``), FAST tokenizer (on synthetic plans), vocabulary and
  policy config."""
  cfg = sft.get_config(preset, **({"model.dtype": "bfloat16"} if bf16 else {}), **overrides)
  fast_tok = fast.fit(synthetic.trajectories(512), cfg.fast)
  tok_model = tok_stage.get_config(preset).model
  layout = dt.TokenizerConfig(**{f: getattr(tok_model, f) for f in ("n_ego", "n_env", "m_ego", "m_env",
                                                                    "decouple")})
  vocab = vocab_lib.Vocab.create(layout, fast_tok, len(text.WORDS), cfg.k)
  model_cfg = dataclasses.replace(cfg.model, vocab_size=vocab.size, max_len=vocab.max_len)
  return cfg, fast_tok, vocab, model_cfg


def sft_data(cfg: sft.SFTConfig, vocab: Any, fast_tok: Any, n: int, rng: np.random.Generator) -> sft.SFTData:
  """``n`` random samples: images, words, ego states, dynamics ids in their slots' ranges, the FAST ids
  of synthetic plans, and BEV occupancy targets when ``cfg.loss.aux_bev`` > 0."""
  w = cfg.world_config()
  k_max = w.num_images - 2
  slot = np.arange(k_max * vocab.tokens_per_step) % vocab.tokens_per_step
  lo, hi = np.asarray(vocab.dyn_low)[slot], np.asarray(vocab.dyn_high)[slot]
  traj = synthetic.trajectories(n, seed=1).astype(np.float32)
  ids, lengths = fast_tok.encode_batch(traj.astype(np.float64))
  aux = None
  if cfg.loss.aux_bev > 0:
    grid = cfg.loss.aux_bev_grid
    cells = (w.bev_height // grid) * (w.bev_width // grid) * cfg.loss.aux_bev_frames
    aux = (rng.random((n, cells)) < 0.1).astype(np.uint8)
  return sft.SFTData(
      images=rng.integers(0, 256, (n, 2, w.image_height, w.image_width, 3), dtype=np.uint8),
      instruction=rng.integers(0, len(text.WORDS), (n, text.MAX_WORDS)).astype(np.int32),
      ego_state=rng.normal(size=(n, 5)).astype(np.float32), trajectory=traj,
      family=np.zeros(n, np.int32), dynamics=(lo + rng.integers(0, 1 << 30, (n, len(slot))) % (hi - lo)
                                              ).astype(np.int32),
      actions=ids, num_actions=lengths, aux=aux)


def sft_task(preset: str, n: int | None = None, bf16: bool = False, **overrides: Any) -> tuple[Any, Any, Any]:
  """(SFT config, policy config, ``sft.make_task``) of ``preset`` (with ``overrides``) on ``n`` random
  samples (default two batches)."""
  cfg, fast_tok, vocab, model_cfg = policy_setup(preset, bf16, **overrides)
  data = sft_data(cfg, vocab, fast_tok, n or 2 * cfg.loop.batch_size, np.random.default_rng(0))
  if data.aux is not None:
    model_cfg = dataclasses.replace(model_cfg, aux_outputs=data.aux.shape[1])
  return cfg, model_cfg, sft.make_task(cfg, data, vocab, model_cfg, {})
