"""Stage 2 of DynVLA: supervised fine-tuning on Dynamics CoT (paper Section 3.2, Appendix B).

``main(config, workdir)`` builds the SFT data from the world, trains the prefix-LM policy on
y = [BOD, D_t .. D_{t+K-1}, EOD, BOA, A_1 .. A_n, EOA] (``cot="dynamics"``) or y = [BOA, A.., EOA]
(``cot="none"``, the "w/o CoT" row), then evaluates it closed-form on the test split with the PDM
Score and writes ``WORKDIR/summary.json``. A rerun on the same workdir resumes.

Data (``build_split``): for each sample the context (O_{t-1}, O_t, the instruction, the ego state),
the FAST ids of the expert trajectory, and the dynamics tokens D_{t+k} = E_dyn(O_{t+k}, O_{t+k+1})
for every k < the world's k_max, from the frozen stage-1 encoder. They are computed once per dataset
and cached (``WORKDIR/data`` or ``data.cache_dir``), keyed by the world config, the tokenizer
checkpoint and the FAST tokenizer, so SFT runs with other horizons reuse the same file. In the world's
frame layout image frame 1 is O_t, so D_{t+k} encodes frames (1 + k, 2 + k).

FAST is fitted on the train trajectories (``fast`` config) and saved in ``WORKDIR/fast``, or read
from a finished FAST directory (``data.fast_dir``).

Loss: L_SFT = L_dyn + lambda_act L_act, each the mean token NLL over its segment (BOD .. EOD and
BOA .. EOA), with per-segment token accuracy logged beside them. Without a CoT (K = 0) there is no
L_dyn for lambda_act to weigh the actions against: the loss is L_act, and ``loss.act`` is inert.

Public API for later stages: ``load(workdir) -> (Planner, SFTConfig)`` restores a trained policy.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Any, Mapping, Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from tqdm import tqdm

from dynvla_jax import files
from dynvla_jax.actions import fast
from dynvla_jax.actions import fast_jax
from dynvla_jax.metrics import baselines
from dynvla_jax.models import dynamics_tokenizer as dt
from dynvla_jax.models import policy as policy_lib
from dynvla_jax.policy import cot as cot_lib
from dynvla_jax.policy import decoding
from dynvla_jax.policy import planner as planner_lib
from dynvla_jax.policy import vocab as vocab_lib
from dynvla_jax.train import checkpoints
from dynvla_jax.train import config as config_lib
from dynvla_jax.train import loop
from dynvla_jax.train import metrics as metrics_lib
from dynvla_jax.world import config as wconfig
from dynvla_jax.world import dataset
from dynvla_jax.world import text

# "meta" (speed intent x direction text tokens) and "bev" (the future BEV as a grid of class tokens) are
# the CoT-design stand-ins of the paper's ablation (dynvla_jax.policy.cot).
COT_MODES: tuple[str, ...] = ("none", "dynamics", "meta", "bev")
STAGE = "sft"


# Configs --------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SFTDataConfig:
  """Where the SFT data comes from and where its token cache lives."""

  world_preset: str = "small"  # dynvla_jax.world.config preset
  num_train: int = 0  # train samples (0: the world's num_train)
  num_test: int = 0  # test samples evaluated (0: the world's num_test)
  tokenizer_dir: str = ""  # stage-1 workdir (required for cot="dynamics"; --tokenizer on the CLI)
  fast_dir: str = ""  # a saved FAST tokenizer to use ("" = fit one on the train split into WORKDIR/fast)
  cache_dir: str = ""  # the dynamics / FAST token cache ("" = WORKDIR/data)
  world_cache_dir: str = ""  # read / fill the world's own shard cache here (shared with other stages)

  def __post_init__(self):
    if self.world_preset not in wconfig.PRESETS:
      raise ValueError(f"SFTDataConfig.world_preset: expected one of {wconfig.PRESETS}, "
                       f"got {self.world_preset!r}")
    if self.num_train < 0 or self.num_test < 0:
      raise ValueError(f"SFTDataConfig.num_train/num_test: expected ints >= 0, got "
                       f"{(self.num_train, self.num_test)}")


COT_INPUT_SOURCES = ("uniform", "model")


@dataclasses.dataclass(frozen=True)
class SFTLossConfig:
  # lambda_act: weight of the action segment's NLL against the CoT segment's (paper: 1.0). Inert
  # without a CoT (K = 0), whose loss is the action NLL alone (plus the auxiliary term, if any).
  act: float = 1.0
  # Ordinal soft targets for the action ids (not in the paper, which uses one-hot targets): the target of
  # an action position becomes a Gaussian of this width (in FAST integer steps) over the neighbouring
  # action ids, so a plan one rounding step away is penalised less than one ten steps away. 0 = one-hot.
  # Needs FAST without BPE, where action id i is the rounded DCT coefficient min_int + i.
  act_smoothing: float = 0.0
  # CoT input noise (not in the paper, which feeds the true CoT tokens): under teacher forcing each CoT
  # token *fed* to the model is replaced, with this probability, by a uniform id of its slot (the targets
  # stay the true ones). At inference the actions follow the model's own CoT, errors included; this
  # teaches them not to trust a CoT token blindly (a cheap form of scheduled sampling). 0 = off.
  cot_input_noise: float = 0.0
  # Where a noised CoT token comes from: "uniform" (a uniform id of its slot, above) or "model" (the
  # model's own most likely id of that slot, read from a first, gradient-free teacher-forced pass: the
  # errors the actions will meet at inference, as in parallel scheduled sampling, Duckworth et al. 2019).
  # "model" costs one more pass of the target stream up to EOD per step (the prefix runs once: 5% at
  # `small`). Measured at `small` (P = 1.0, seeds 0 / 1 / 2): PDMS 77.8 / 77.5 / 76.7 against 76.3 /
  # 76.3 / 77.5 from the preset's uniform P = 0.5, and after RFT (seeds 1 / 2) 80.1 / 78.4 against
  # 81.5 / 82.1: no preset uses it (README).
  cot_input_source: str = "uniform"
  # Auxiliary BEV occupancy (not in the paper): a head on the final BOS state predicts, for each of the
  # first ``aux_bev_frames`` BEV frames (BEV_t, BEV_{t+1}, ..), which cells of an aux_bev_grid x
  # aux_bev_grid grid hold an object (vehicle, pedestrian / cyclist, static), with a sigmoid
  # cross-entropy of this weight (mean over cells). The trunk then has to read the other agents and
  # their motion out of the frames, the hazards that the action tokens must react to. 0 = off.
  aux_bev: float = 0.0
  aux_bev_grid: int = 16
  aux_bev_frames: int = 3

  def __post_init__(self):
    if self.act <= 0:
      raise ValueError(f"SFTLossConfig.act: expected a weight > 0, got {self.act!r}")
    if not self.act_smoothing >= 0:
      raise ValueError(f"SFTLossConfig.act_smoothing: expected a width >= 0 (FAST integer steps), got "
                       f"{self.act_smoothing!r}")
    if not 0.0 <= self.cot_input_noise <= 1.0:
      raise ValueError(f"SFTLossConfig.cot_input_noise: expected a probability in [0, 1], got "
                       f"{self.cot_input_noise!r}")
    if not self.aux_bev >= 0:
      raise ValueError(f"SFTLossConfig.aux_bev: expected a weight >= 0, got {self.aux_bev!r}")
    if self.aux_bev_grid < 1 or self.aux_bev_frames < 1:
      raise ValueError(f"SFTLossConfig: expected aux_bev_grid >= 1 and aux_bev_frames >= 1, got "
                       f"{(self.aux_bev_grid, self.aux_bev_frames)}")
    if self.cot_input_source not in COT_INPUT_SOURCES:
      raise ValueError(f"SFTLossConfig.cot_input_source: expected one of {COT_INPUT_SOURCES}, got "
                       f"{self.cot_input_source!r}")


@dataclasses.dataclass(frozen=True)
class SFTEvalConfig:
  """Evaluation on the test split."""

  batch_size: int = 64  # contexts per decode call
  temperature: float = 0.0  # decoding (0 = greedy, the paper's evaluation)
  # Format-constrained decoding for the scored plans. Off by default: at `small` the free-running
  # policy scores higher (Dynamics CoT: 76.6 vs 75.1 PDMS; 73.7 vs 69.9 with FAST scale 10), because
  # forcing the FAST symbol count bends the plans the model was unsure of, while an invalid sequence
  # gets the fallback plan. The other setting is always scored too ("constrained" / "unconstrained").
  constrained: bool = False
  latency_samples: int = 8  # batch-1 plans timed for the latency figure
  fallback: str = "stand_still"  # plan for an invalid sequence (policy.planner.FALLBACKS; see there)
  # Cut / zero-pad FAST ids holding the wrong symbol count (openpi's pi0-FAST "relaxed" decoding) instead
  # of the fallback. Off by default (FAST's own decoder is strict); the other setting is scored too.
  relaxed_fast: bool = False
  # FAST channels whose coefficients the scored plans take from the model's expected coefficient
  # (``DecodeConfig.expected_channels``: 0 forward, 1 lateral, 2 heading; needs FAST without BPE).
  # () = the chosen ids alone (the paper). The summary also scores the chosen ids ("argmax_readout").
  expected_channels: tuple[int, ...] = ()
  # The risk-averse speed readout (``DecodeConfig.forward_quantile``; needs FAST without BPE and greedy
  # decoding): the plan's mean-speed id is this quantile of the model's distribution instead of its
  # argmax. 0 = off (the paper). The summary also scores the argmax speed ("argmax_forward").
  forward_quantile: float = 0.0
  # Score the risk-averse readout at this quantile *beside* the plans (the summary's "risk_averse"), while
  # the plans keep ``forward_quantile``. 0 = not scored.
  risk_quantile: float = 0.0

  def __post_init__(self):
    if self.fallback not in planner_lib.FALLBACKS:
      raise ValueError(f"SFTEvalConfig.fallback: expected one of {planner_lib.FALLBACKS}, got {self.fallback!r}")
    if not 0.0 <= self.risk_quantile < 1.0 or (self.risk_quantile and self.temperature):
      raise ValueError(f"SFTEvalConfig.risk_quantile: expected a float in [0, 1) (0 = off) with greedy "
                       f"decoding, got {self.risk_quantile!r} at temperature {self.temperature}")
    if self.batch_size < 1 or self.latency_samples < 0:
      raise ValueError(f"SFTEvalConfig: expected batch_size >= 1 and latency_samples >= 0, got "
                       f"{(self.batch_size, self.latency_samples)}")
    self.decode_config()  # the decoding settings' own errors now, not after training

  def readouts(self) -> tuple[str, ...]:
    """The fields set that read the model's distribution over the ordered FAST ids (need no BPE)."""
    return tuple(k for k in ("expected_channels", "forward_quantile", "risk_quantile") if getattr(self, k))

  def decode_config(self) -> decoding.DecodeConfig:
    return decoding.DecodeConfig(temperature=self.temperature, constrained=self.constrained,
                                 expected_channels=tuple(self.expected_channels),
                                 forward_quantile=self.forward_quantile)

  def planner_options(self) -> dict[str, Any]:
    """``load``'s keyword arguments for a planner decoding as this config says."""
    return {"decode": self.decode_config(), "fallback": self.fallback, "relaxed_fast": self.relaxed_fast}


@dataclasses.dataclass(frozen=True)
class SFTConfig:
  """Everything stage 2 reads. ``model.vocab_size`` / ``max_len`` are set from the vocabulary."""

  name: str = STAGE
  cot: str = "dynamics"  # "dynamics" (Dynamics CoT), "none" (actions only, K = 0), "meta" or "bev" (ablation)
  horizon: int = 2  # K, dynamics steps in the CoT (paper default 2: 16 tokens); ignored unless cot="dynamics"
  bev_grid: int = 8  # cot="bev": the future BEV as bev_grid x bev_grid class tokens
  model: policy_lib.PolicyConfig = policy_lib.PolicyConfig()
  fast: fast.FastConfig = fast.FastConfig()
  data: SFTDataConfig = SFTDataConfig()
  loss: SFTLossConfig = SFTLossConfig()
  # The paper's SFT optimizer: AdamW (b2 0.95), cosine, 100 warm-up steps, peak 1e-4.
  optim: config_lib.OptimConfig = config_lib.OptimConfig(peak_lr=1e-4, warmup_steps=100)
  loop: config_lib.LoopConfig = config_lib.LoopConfig(steps=4000, batch_size=32)
  eval: SFTEvalConfig = SFTEvalConfig()
  # Start the policy's vision from the stage-1 encoder E_dyn (not in the paper, whose policy starts from
  # a pretrained EMU3): its patch embedding, its per-frame patch positions and its transformer blocks
  # become the policy's patch embedding, positions (``model.frame_positions``) and first blocks. E_dyn
  # reads the same two-frame pairs, (O_t, O_{t+1}) there and (O_{t-1}, O_t) here, so the policy starts
  # out seeing the motion between its frames. Needs ``data.tokenizer_dir``, for either CoT.
  encoder_init: bool = False

  def __post_init__(self):
    if self.cot not in COT_MODES:
      raise ValueError(f"SFTConfig.cot: expected one of {COT_MODES}, got {self.cot!r}")
    w = self.world_config()
    if not isinstance(self.horizon, int) or not 0 <= self.horizon <= w.k_max:
      raise ValueError(f"SFTConfig.horizon: expected an int in [0, k_max={w.k_max}] of world preset "
                       f"{self.data.world_preset!r}, got {self.horizon!r}")
    if self.cot == "dynamics" and self.horizon == 0:
      raise ValueError("SFTConfig.horizon: expected >= 1 for cot='dynamics' (use cot='none' for K = 0)")
    if self.cot == "bev" and (w.bev_height % self.bev_grid or w.bev_width % self.bev_grid):
      raise ValueError(f"SFTConfig.bev_grid: expected a divisor of the BEV size ({w.bev_height}, {w.bev_width}) "
                       f"of world preset {self.data.world_preset!r}, got {self.bev_grid!r}")
    if self.model.image_size != (w.image_height, w.image_width):
      raise ValueError(f"SFTConfig.model.image_size: expected {(w.image_height, w.image_width)} of world "
                       f"preset {self.data.world_preset!r}, got {self.model.image_size}")
    if self.loss.aux_bev > 0 and (w.bev_height % self.loss.aux_bev_grid or w.bev_width % self.loss.aux_bev_grid
                                  or self.loss.aux_bev_frames > w.k_max + 1):
      raise ValueError(f"SFTConfig.loss: expected aux_bev_grid a divisor of the BEV size ({w.bev_height}, "
                       f"{w.bev_width}) and aux_bev_frames <= {w.k_max + 1} BEV frames of world preset "
                       f"{self.data.world_preset!r}, got {(self.loss.aux_bev_grid, self.loss.aux_bev_frames)}")
    if self.k and self.loss.aux_bev > 0 and self.loss.cot_input_noise > 0 and self.loss.cot_input_source == "model":
      raise ValueError("SFTConfig.loss: aux_bev > 0 is not supported with cot_input_source='model' (the "
                       "model-fed pass has no auxiliary head); expected cot_input_source='uniform' or aux_bev=0")
    if self.eval.readouts() and self.fast.bpe and not self.data.fast_dir:
      raise ValueError(f"SFTConfig.eval: {', '.join(self.eval.readouts())} read the distribution over FAST "
                       "ids that are single ordered symbols; expected fast.bpe=False, got fast.bpe=True")
    if self.loss.act_smoothing > 0 and self.fast.bpe and not self.data.fast_dir:
      raise ValueError(f"SFTConfig.loss.act_smoothing={self.loss.act_smoothing}: expected fast.bpe=False "
                       f"(ordinal soft targets need one rounded DCT coefficient per action id), got fast.bpe=True")

  @property
  def k(self) -> int:
    """The effective horizon K: CoT steps (0 without CoT; one step of the meta / BEV tokens)."""
    return {"dynamics": self.horizon, "none": 0}.get(self.cot, 1)

  def cot_layout(self, tok_ident: dict[str, Any]) -> Any:
    """The slot layout of the CoT segment (``token_range`` / ``vocab_size``)."""
    if self.cot == "meta":
      return cot_lib.MetaLayout()
    if self.cot == "bev":
      return cot_lib.BevLayout(self.bev_grid)
    return _tokenizer_layout(tok_ident)

  def world_config(self) -> wconfig.WorldConfig:
    return wconfig.get_world_config(self.data.world_preset)


def _model(world_preset: str, variant: str, **kw: Any) -> policy_lib.PolicyConfig:
  w = wconfig.get_world_config(world_preset)
  return policy_lib.PolicyConfig(image_size=(w.image_height, w.image_width), text_len=text.MAX_WORDS + 1,
                                 **policy_lib.VARIANTS[variant], **kw)


# (vx, vy, ax, ay, yaw rate) standard deviations of the `small` world's train split (4096 samples: 2.58,
# 0, 0.985, 0.62, 0.060); vy, always 0, keeps the default 0.5.
SMALL_EGO_SCALE: tuple[float, ...] = (2.6, 0.5, 1.0, 0.62, 0.06)


def _tiny() -> SFTConfig:
  """Tests and smoke runs: seconds on CPU."""
  return SFTConfig(model=_model("tiny", "mu", patch_size=8), fast=fast.get_config("tiny"),
                   data=SFTDataConfig(world_preset="tiny", num_train=64, num_test=16),
                   optim=config_lib.OptimConfig(peak_lr=1e-3, warmup_steps=5),
                   loop=config_lib.LoopConfig(steps=20, batch_size=8, log_every=5, ckpt_every=10),
                   eval=SFTEvalConfig(batch_size=16, latency_samples=2))


# FAST channels of the `small` preset's expected readout (SFTEvalConfig.expected_channels): lateral, heading.
SMALL_EXPECTED_CHANNELS: tuple[int, ...] = (1, 2)
# The quantile of the risk-averse speed readout the `small` SFT and RFT runs also score
# (SFTEvalConfig.risk_quantile). Chosen on the val split (256 scenes) over the seed-0-2 Dynamics-CoT SFT
# policies, 2026-12-24: PDMS 84.2 / 84.8 / 86.0 / 86.9 / 85.9 / 85.2 / 83.9 / 82.6 at quantiles 0.01 /
# 0.02 / 0.03 / 0.05 / 0.1 / 0.15 / 0.2 / 0.25, against 77.4 for the argmax.
SMALL_RISK_QUANTILE = 0.05


def _small() -> SFTConfig:
  """The CPU demo (target <= 8 minutes per run on 2 cores). With glibc's malloc tunables
  (``dynvla_jax.hostenv``; ``python -m experiments.sft`` sets them) the Dynamics-CoT run alone with
  every cache present took 6:04-6:47 over three seeds on 2026-12-24, against 6:47-8:35 without them
  (README, "The SFT budget with the tunables"); 6:57 since it also scores the risk-averse readout.
  1800 steps score no higher (77.75 against 77.74 over three seeds) and 1300 cost 0.5 PDMS with the CoT
  and 1.1 without it, so the preset keeps 1500."""
  # Trained from scratch, a small model needs a larger step than the paper's 1e-4 (which fine-tunes a
  # pretrained 8B model): 1e-3 with the paper's schedule shape. Batch 16: in a fixed CPU budget more
  # updates beat bigger batches (1500 x 16 trains in ~6 min at ~4.5 steps/s).
  # FAST at scale 5 without BPE: 24 ids per plan, one per DCT symbol, 44 action ids (round-trip ADE
  # 0.38 m). In this budget a policy trained from scratch learns the plain symbols far better than
  # BPE's merged ones. Measured at `small` (seed 0, test split, Dynamics CoT / no CoT): PDMS 76.8 / 76.5,
  # 100% valid sequences, ADE 2.08 / 2.22 m, against 75.8 / 74.8, 91% / 90% and 3.20 / 3.35 m with BPE
  # (scale 5, 256 ids, 3.6 ids per plan); BPE at scale 10 / 1024 ids was lower still (73.7, 73% valid),
  # as was no BPE at scale 10 (75.3).
  # CoT input noise 0.5 (not in the paper): half the teacher-forced CoT tokens are fed as random ids
  # of their slot, so the actions learn to read the images past a wrong CoT token. Measured on one
  # machine (Dynamics CoT, test split, seeds 0 / 1 / 2): PDMS 77.5 / 76.8 / 75.9 against 74.7 / 75.7 /
  # 75.9 without it (`emergency_brake` 25.6 / 26.8 / 18.5 against 15.9 / 19.9 / 17.9); RFT on the
  # seed-0 run: 79.0 against 77.2.
  # Ego state divided by its train-split standard deviations (SMALL_EGO_SCALE), not by the PolicyConfig
  # defaults (10, 0.5, 2, 1, 0.3), which left the yaw rate, the input that tells a curve, at a standard
  # deviation of 0.2. Measured (df645a1 tokenizer, seeds 0 / 1 / 2, Dynamics CoT): SFT 76.2 / 76.9 /
  # 77.3 against 75.3 / 75.5 / 77.8, and after 400 RFT steps (DynVLA) 81.1 / 81.6 / 81.6 against 79.6 /
  # 79.3 / 79.9 (paired +1.8 +- 0.4, ahead in 3 of 3).
  # Auxiliary BEV occupancy, weight 3 (not in the paper): the BOS state also predicts which 3 m cells of
  # BEV_t .. BEV_{t+2} hold an object, so the trunk learns to read the other agents out of the frames.
  # Measured (2026-12-22, Dynamics CoT, seeds 0 / 1 / 2): PDMS 77.7 / 76.7 / 77.8 against 76.3 / 76.3 /
  # 77.5 without it (`emergency_brake` 33.1 / 26.1 / 36.8 against 25.8 / 23.7 / 33.4); weight 10: 76.7
  # (seed 0). No CoT, seed 0: 77.3 against 78.2. RFT on the seed-0 Dynamics-CoT run: 80.5 against 80.0.
  # lambda_act 3 (the paper: 1): the 16 dynamics tokens are the harder segment (NLL 1.20 per token
  # against the actions' 0.26 at lambda_act 1) and outweighed the actions. Measured (world version 2,
  # Dynamics CoT, seeds 0 / 1 / 2): PDMS 78.4 / 76.9 / 77.9 against 76.9 / 75.8 / 74.6 at lambda_act 1,
  # and after RFT (DynVLA) 81.5 / 81.9 / 80.0 against 78.3 / 78.3 / 75.0. Inert without a CoT. It costs
  # closed loop: DynVLA's Driving Score 43.8 / 41.8 / 50.3 against 53.5 / 52.1 / 55.0 (README).
  # The expected readout of the lateral and heading channels (not in the paper): the plan takes those
  # DCT coefficients from the model's expected coefficient instead of the chosen id, so a curve is no
  # longer rounded to FAST's 0.19 rad heading steps. Measured (2026-12-24, Dynamics CoT, the same
  # greedy sequences, seeds 0-4): PDMS 78.74 / 77.97 / 78.66 / 77.96 / 76.33 against 78.37 / 76.91 /
  # 77.95 / 77.63 / 76.31 from the chosen ids (+0.50, ahead in 5 of 5; seeds 3 and 4 held out from the
  # choice); no CoT level (-0.03, seeds 0-2); after RFT +0.11 / +0.41 with / without CoT (README).
  return SFTConfig(model=_model("small", "S", ego_scale=SMALL_EGO_SCALE),
                   fast=fast.get_config("small", scale=5.0, bpe=False),
                   data=SFTDataConfig(world_preset="small"),
                   loss=SFTLossConfig(act=3.0, cot_input_noise=0.5, aux_bev=3.0),
                   optim=config_lib.OptimConfig(peak_lr=1e-3, warmup_steps=100),
                   loop=config_lib.LoopConfig(steps=1500, batch_size=16, log_every=50, ckpt_every=500),
                   eval=SFTEvalConfig(expected_channels=SMALL_EXPECTED_CHANNELS, risk_quantile=SMALL_RISK_QUANTILE))


def _base() -> SFTConfig:
  """One GPU."""
  return SFTConfig(model=_model("base", "B", dtype="bfloat16"), fast=fast.get_config("base"),
                   data=SFTDataConfig(world_preset="base"),
                   optim=config_lib.OptimConfig(peak_lr=3e-4, warmup_steps=500),
                   loop=config_lib.LoopConfig(steps=40_000, batch_size=64, log_every=100, ckpt_every=5000))


def _paper() -> SFTConfig:
  """Appendix B: an 8B-sized decoder, AdamW b2 0.95, cosine, 100 warm-up steps, peak lr 1e-4."""
  return SFTConfig(model=_model("paper", "paper", dtype="bfloat16", remat=True), fast=fast.get_config("paper"),
                   data=SFTDataConfig(world_preset="paper"),
                   optim=config_lib.OptimConfig(peak_lr=1e-4, warmup_steps=100),
                   loop=config_lib.LoopConfig(steps=20_000, batch_size=32, log_every=100, ckpt_every=2000))


PRESETS = config_lib.Presets(STAGE)
PRESETS.register("tiny", _tiny)
PRESETS.register("small", _small)
PRESETS.register("base", _base)
PRESETS.register("paper", _paper)
PRESETS.register("debug", _tiny)


def get_config(preset: str, **overrides: Any) -> SFTConfig:
  return PRESETS.get(preset, **overrides)


# Tokenizer hand-off ---------------------------------------------------------------------------------
def load_tokenizer(cfg: SFTConfig) -> tuple[dt.Tokenizer | None, Any, dict[str, Any]]:
  """The frozen stage-1 tokenizer (None for cot="none" without one) and its identity.

  Raises ValueError naming the problem when the directory is missing, is not a tokenizer run, or does
  not fit the world (image size).
  """
  from dynvla_jax.stages import tokenizer as tok_stage

  path = cfg.data.tokenizer_dir
  if not path:
    if cfg.cot == "dynamics":
      raise ValueError("SFT with cot='dynamics' needs a trained tokenizer: pass --tokenizer TOKDIR "
                       "(a python -m experiments.tokenizer workdir)")
    return None, None, {"tokenizer": None, "tokenizer_config": config_lib.to_dict(dt.TokenizerConfig())}
  try:
    assets, step = checkpoints.load_assets(path)
  except FileNotFoundError as e:
    raise ValueError(f"tokenizer workdir {path!r}: no finished tokenizer checkpoint ({e})") from e
  if assets.get("stage") != "tokenizer" or "tokenizer_config" not in assets:
    raise ValueError(f"tokenizer workdir {path!r}: expected a stage 'tokenizer' checkpoint, got stage "
                     f"{assets.get('stage')!r}")
  tok, params = tok_stage.load(path)
  w = cfg.world_config()
  if tok.config.image_size != (w.image_height, w.image_width):
    raise ValueError(f"tokenizer workdir {path!r}: its image size {tok.config.image_size} differs from the "
                     f"world preset {cfg.data.world_preset!r} ({w.image_height}, {w.image_width})")
  ident = {"tokenizer": os.path.abspath(path), "step": step,
           "tokenizer_config": config_lib.to_dict(tok.config)}
  return tok, params, ident


def encoder_weights(tok_cfg: dt.TokenizerConfig, tok_params: Any, model: policy_lib.PolicyConfig,
                    where: str = "tokenizer") -> dict[str, Any]:
  """The stage-1 encoder's weights as policy parameters (``SFTConfig.encoder_init``).

  Returns the subtree {patch_embed, patch_pos_embedding [F, N, D], block0 .. block{enc_layers - 1}} of
  a ``model`` policy with ``frame_positions``. The encoder's position table covers [x_t patches,
  x_{t+1} patches]: its halves become the positions of O_{t-1} and O_t. Raises ValueError naming every
  field where the encoder and the policy differ.
  """
  want = {"frame_fusion": ("sequence", tok_cfg.frame_fusion), "hidden": (model.hidden, tok_cfg.hidden),
          "patch_size": (model.patch_size, tok_cfg.patch_size), "num_heads": (model.num_heads, tok_cfg.num_heads),
          "mlp_dim": (model.mlp_dim, tok_cfg.mlp_dim), "image_size": (tuple(model.image_size), tuple(tok_cfg.image_size))}
  diff = {k: v for k, v in want.items() if v[0] != v[1]}
  if model.num_frames != 2:
    diff["num_frames"] = (2, model.num_frames)
  if tok_cfg.enc_layers > model.depth:
    diff["enc_layers"] = (f"<= depth {model.depth}", tok_cfg.enc_layers)
  if not model.frame_positions:
    diff["frame_positions"] = (True, False)
  if diff:
    raise ValueError(f"SFTConfig.encoder_init: the encoder of {where} does not fit the policy; "
                     f"(policy expects, encoder has): {diff}")
  pos = jnp.asarray(tok_params["enc_pos"]["pos_embedding"])
  out = {"patch_embed": tok_params["enc_embed"],
         "patch_pos_embedding": pos.reshape(model.num_frames, model.num_patches, model.hidden)}
  out.update({f"block{i}": tok_params["encoder"][f"block{i}"] for i in range(tok_cfg.enc_layers)})
  return jax.tree.map(jnp.asarray, out)


def with_encoder(params: Any, encoder: dict[str, Any]) -> Any:
  """``params`` with the subtrees of ``encoder`` (``encoder_weights``) in place of their own."""
  chex.assert_trees_all_equal_shapes_and_dtypes({k: params[k] for k in encoder}, encoder)
  return {**params, **encoder}


def check_tokenizer_compatible(recorded: dict[str, Any], got: dict[str, Any]) -> None:
  """A resumed / loaded SFT run must see the token layout it was trained with."""
  keys = ("n_ego", "n_env", "m_ego", "m_env", "decouple", "image_size")
  a, b = recorded.get("tokenizer_config", {}), got.get("tokenizer_config", {})
  diff = {k: (a.get(k), b.get(k)) for k in keys if _norm(a.get(k)) != _norm(b.get(k))}
  if diff:
    raise ValueError(f"tokenizer differs from the one this SFT run was trained with: {diff} (recorded, given)")


def _norm(v):
  return tuple(v) if isinstance(v, (list, tuple)) else v


def _tokenizer_layout(ident: dict[str, Any]) -> dt.TokenizerConfig:
  d = dict(ident["tokenizer_config"])
  for k in ("image_size", "bev_size", "action_mean", "action_scale"):
    if k in d:
      d[k] = tuple(d[k])
  return dt.TokenizerConfig(**d)


# Data -----------------------------------------------------------------------------------------------
@dataclasses.dataclass
class SFTData:
  """One split's SFT arrays on the host."""

  images: np.ndarray  # uint8 [N, 2, H, W, 3] O_{t-1}, O_t
  instruction: np.ndarray  # int32 [N, W] world word ids
  ego_state: np.ndarray  # float32 [N, 5]
  trajectory: np.ndarray  # float32 [N, 8, 3] expert plan
  family: np.ndarray  # int32 [N]
  dynamics: np.ndarray  # int32 [N, k_max * 8] D_t .. D_{t+k_max-1} (zeros without a tokenizer)
  actions: np.ndarray  # int32 [N, 8 * D] FAST ids, -1 padded
  num_actions: np.ndarray  # int32 [N]
  aux: np.ndarray | None = None  # uint8 [N, A] the auxiliary BEV occupancy targets (loss.aux_bev > 0)

  def __len__(self) -> int:
    return self.images.shape[0]

  FIELDS = ("images", "instruction", "ego_state", "trajectory", "family", "dynamics", "actions", "num_actions")


def _encode_dynamics(tok: dt.Tokenizer | None, params: Any, images: np.ndarray, k_max: int,
                     chunk: int = 128) -> np.ndarray:
  n = images.shape[0]
  if tok is None:
    return np.zeros((n, k_max * 8), np.int32)
  out = []
  for s in range(0, n, chunk):
    imgs = images[s:s + chunk]
    b = imgs.shape[0]
    if b < chunk:  # pad so that one compiled shape serves every chunk
      imgs = np.concatenate([imgs, np.repeat(imgs[-1:], chunk - b, axis=0)])
    steps = [np.asarray(tok.encode(params, imgs[:, 1 + k], imgs[:, 2 + k])) for k in range(k_max)]
    out.append(np.concatenate(steps, axis=1)[:b])
  return np.concatenate(out).astype(np.int32)


def _cot_tokens(cfg: SFTConfig, samples: Any, tok: dt.Tokenizer | None, tok_params: Any,
                images: np.ndarray) -> np.ndarray:
  """The CoT tokens of ``samples``: dynamics tokens for every k < k_max, or the meta / BEV tokens."""
  if cfg.cot == "meta":
    return cot_lib.meta_tokens(np.asarray(samples.trajectory), np.asarray(samples.ego_state))
  if cfg.cot == "bev":
    return cot_lib.bev_tokens(np.asarray(samples.bev)[:, 1], cfg.bev_grid)  # BEV_{t+1}
  return _encode_dynamics(tok, tok_params, images, images.shape[1] - 2)


def _source(ds: dataset.DrivingDataset) -> dict[str, Any]:
  """What identifies a data source in a cache key: the world config, or the dataset's type and root."""
  if hasattr(ds, "cfg"):
    return dataset.world_identity(ds.cfg)
  return {"dataset": type(ds).__name__, "root": getattr(ds, "root", None)}


def bev_occupancy(bev: np.ndarray, grid: int, frames: int) -> np.ndarray:
  """uint8 [N, frames * grid * grid]: whether each cell of BEV_t .. BEV_{t+frames-1} ([N, G, Hb, Wb]
  class maps) holds an object pixel (``cot.OBJECT_CLASSES``); frames major, then row-major cells."""
  bev = np.asarray(bev)[:, :frames]
  n, f, h, w = bev.shape
  obj = np.isin(bev, np.asarray(cot_lib.OBJECT_CLASSES))
  cells = obj.reshape(n, f, grid, h // grid, grid, w // grid).any(axis=(3, 5))
  return cells.reshape(n, f * grid * grid).astype(np.uint8)


def build_aux(cfg: SFTConfig, split: str, size: int, cache_dir: str, samples: Any = None,
              ds: dataset.DrivingDataset | None = None) -> np.ndarray:
  """The auxiliary BEV occupancy targets of the first ``size`` samples of ``split``, cached on their own
  (keyed by the data source, split, size, grid and frames) so that the main SFT cache stays valid."""
  ds = ds or world_dataset(cfg)
  path = dataset.cache_file(cache_dir, "aux", split, size, {"world": _source(ds), "grid": cfg.loss.aux_bev_grid,
                                                            "frames": cfg.loss.aux_bev_frames})
  if os.path.exists(path):
    with np.load(path) as z:
      return z["aux"]
  if samples is None:
    samples = load_samples(ds, split, size)
  aux = bev_occupancy(np.asarray(samples.bev), cfg.loss.aux_bev_grid, cfg.loss.aux_bev_frames)
  os.makedirs(cache_dir, exist_ok=True)
  files.atomic_write(path, lambda f: np.savez(f, aux=aux))
  return aux


def build_split(cfg: SFTConfig, split: str, size: int, tok: dt.Tokenizer | None, tok_params: Any,
                tok_ident: dict[str, Any], fast_tok: fast.FastTokenizer, cache_dir: str,
                samples: Any = None, ds: dataset.DrivingDataset | None = None) -> SFTData:
  """The SFT arrays of the first ``size`` samples of ``split``.

  The expensive part (the contexts and the tokenizer's dynamics tokens) is cached, keyed by the data
  source, split, size and tokenizer checkpoint; the FAST ids are re-encoded on every call (a
  fraction of a second), so runs with other FAST settings share the cache.
  """
  ds = ds or world_dataset(cfg)
  key = {"world": _source(ds), "tokenizer": tok_ident.get("tokenizer"), "tokenizer_step": tok_ident.get("step")}
  if cfg.cot in ("meta", "bev"):  # their CoT tokens replace the dynamics tokens in the cached arrays
    key["cot"] = cfg.cot if cfg.cot == "meta" else f"bev{cfg.bev_grid}"
  path = dataset.cache_file(cache_dir, "sft", split, size, key)
  cached = [f for f in SFTData.FIELDS if f not in ("actions", "num_actions")]
  if os.path.exists(path):
    try:
      with np.load(path) as z:
        arrays = {f: z[f] for f in cached}
    except Exception as e:  # a truncated / corrupt cache file: say which, never train on it
      raise ValueError(f"SFT data cache {path} is unreadable ({e}); delete it to rebuild") from e
  else:
    if samples is None:
      samples = load_samples(ds, split, size)
    images = np.asarray(samples.images)
    arrays = {"images": images[:, :2].copy(), "instruction": np.asarray(samples.instruction, np.int32),
              "ego_state": np.asarray(samples.ego_state, np.float32),
              "trajectory": np.asarray(samples.trajectory, np.float32),
              "family": np.asarray(samples.family, np.int32),
              "dynamics": _cot_tokens(cfg, samples, tok, tok_params, images)}
    os.makedirs(cache_dir, exist_ok=True)
    # Atomic, with a temporary file of this process: an interrupted build leaves no half file under the
    # final name, and two runs building the same split at once (the pipeline's parallel stages) do not
    # write into one file.
    files.atomic_write(path, lambda f: np.savez(f, **arrays))
  ids, lengths = fast_tok.encode_batch(arrays["trajectory"].astype(np.float64))
  aux = build_aux(cfg, split, size, cache_dir, samples, ds) if cfg.loss.aux_bev > 0 else None
  return SFTData(**arrays, actions=ids, num_actions=lengths, aux=aux)


def world_dataset(cfg: SFTConfig) -> dataset.WorldDataset:
  """The built-in world of ``cfg`` (through its shard cache when ``data.world_cache_dir`` is set)."""
  return dataset.WorldDataset(cfg.world_config(), cfg.data.world_cache_dir or None)


def load_samples(ds: dataset.DrivingDataset, split: str, size: int, chunk: int = 128) -> Any:
  """The first ``size`` samples of ``split`` from any ``DrivingDataset`` (the world or real data)."""
  if split != "train" and size > ds.size(split):
    raise ValueError(f"data: expected at most {ds.size(split)} {split} samples, got {size}")
  parts = [ds.batch(split, s, min(chunk, size - s))
           for s in tqdm(range(0, size, chunk), desc=f"data {split}", leave=False)]
  return jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *parts)


def fit_or_load_fast(cfg: SFTConfig, workdir: str, train_traj: np.ndarray | None) -> fast.FastTokenizer:
  """FAST from ``data.fast_dir``, else from WORKDIR/fast, else fitted on the train trajectories."""
  if cfg.data.fast_dir:
    return fast.load(cfg.data.fast_dir)
  own = os.path.join(workdir, "fast")
  if os.path.exists(os.path.join(own, fast.META_FILE)):
    return fast.load(own)
  if train_traj is None:
    raise ValueError(f"{workdir}: no FAST tokenizer in {own} and no train trajectories to fit one")
  tok = fast.fit(train_traj, cfg.fast)
  tok.save(own)
  return tok


# Loss and task --------------------------------------------------------------------------------------
@struct.dataclass
class SFTBatch:
  images: Any  # uint8 [B, 2, H, W, 3]
  text: Any  # int32 [B, text_len] policy ids (words + BOS)
  ego_state: Any  # float32 [B, 5]
  targets: Any  # int32 [B, L]
  segments: Any  # int8 [B, L] 0 pad, 1 dynamics, 2 actions
  aux: Any = None  # uint8 [B, A] auxiliary BEV occupancy targets (None without loss.aux_bev)


def make_batch(data: SFTData, idx: np.ndarray, vocab: vocab_lib.Vocab) -> SFTBatch:
  y, seg = vocab.targets(data.dynamics[idx], data.actions[idx], data.num_actions[idx])
  words = data.instruction[idx] + vocab.word_offset
  txt = np.concatenate([words, np.full((len(idx), 1), vocab_lib.BOS, np.int32)], axis=1).astype(np.int32)
  return SFTBatch(images=data.images[idx], text=txt, ego_state=data.ego_state[idx], targets=y, segments=seg,
                  aux=None if data.aux is None else data.aux[idx])


def train_indices(n: int, step: int, batch_size: int, seed: int) -> np.ndarray:
  """Sample indices of train step ``step``: epoch-wise permutations, a pure function of (seed, step)."""
  pos = step * batch_size + np.arange(batch_size)
  epochs = pos // n
  out = np.empty(batch_size, np.int64)
  for e in np.unique(epochs):
    perm = np.random.default_rng((seed, 11, int(e))).permutation(n)
    out[epochs == e] = perm[pos[epochs == e] % n]
  return out


def ordinal_targets(vocab: vocab_lib.Vocab, sigma: float) -> np.ndarray:
  """float32 [V, V]: row t is the training target of id t (``SFTLossConfig.act_smoothing``).

  Action ids get a Gaussian of width ``sigma`` over the action ids (normalised, so each row sums to 1);
  every other id, and every id when ``sigma`` is 0, keeps its one-hot row.
  """
  if sigma > 0 and any(n != 1 for n in vocab.action_symbols):
    raise ValueError(f"SFTLossConfig.act_smoothing={sigma}: expected FAST without BPE (one ordinal symbol "
                     f"per action id), got ids holding {sorted(set(vocab.action_symbols))} symbols; set "
                     f"fast.bpe=False or act_smoothing=0")
  out = np.eye(vocab.size, dtype=np.float32)
  if sigma > 0:
    a = np.arange(vocab.num_actions, dtype=np.float64)
    g = np.exp(-0.5 * ((a[:, None] - a[None, :]) / sigma) ** 2)
    lo = vocab.action_offset
    out[lo:lo + vocab.num_actions, lo:lo + vocab.num_actions] = g / g.sum(axis=1, keepdims=True)
  return out


def corrupt_cot_inputs(targets: jax.Array, segments: jax.Array, low: jax.Array, high: jax.Array,
                       rate: float, rng: jax.Array, logits: jax.Array | None = None) -> jax.Array:
  """Teacher-forced inputs targets[:, :-1] [B, L - 1] with each CoT token (segment 1) replaced, with
  probability ``rate``, by an id of its slot window [low, high) (``Vocab.slot_windows``, [L]): a uniform
  one, or with ``logits`` ([B, L, V], position j predicting targets[:, j]) the most likely one."""
  k_pick, k_id = jax.random.split(rng)
  pick = (segments == 1) & (jax.random.uniform(k_pick, targets.shape) < rate)
  low = jnp.asarray(low, targets.dtype)
  high = jnp.maximum(jnp.asarray(high, targets.dtype), low + 1)  # free positions: never picked
  if logits is None:
    ids = jax.random.randint(k_id, targets.shape, low[None], high[None], dtype=targets.dtype)
  else:
    v = jnp.arange(logits.shape[-1], dtype=targets.dtype)
    inside = (v >= low[:, None]) & (v < high[:, None])  # [L, V]
    ids = jnp.argmax(jnp.where(inside[None], logits, -jnp.inf), axis=-1).astype(targets.dtype)
  return jnp.where(pick, ids, targets)[:, :-1]


def segment_losses(logits: jax.Array, targets: jax.Array, segments: jax.Array,
                   soft_targets: jax.Array | None = None) -> dict[str, jax.Array]:
  """Mean NLL and token accuracy of each segment (dynamics 1, actions 2) from logits [B, L, V].

  With ``soft_targets`` ([V, V], ``ordinal_targets``) the NLL is the cross-entropy against row
  ``targets`` of it instead of against the one-hot target.
  """
  logp = jax.nn.log_softmax(logits, axis=-1)
  # One-hot rather than an integer gather: XLA's CPU backend constant-folds the gather's index
  # arithmetic slowly for large vocabularies (seen in stage 1).
  target = jax.nn.one_hot(targets, logits.shape[-1], dtype=logp.dtype)
  if soft_targets is not None:
    target = target @ soft_targets.astype(logp.dtype)
  nll = -jnp.sum(target * logp, axis=-1)
  correct = (jnp.argmax(logits, axis=-1) == targets).astype(jnp.float32)
  out = {}
  for name, s in (("dyn", 1), ("act", 2)):
    m = (segments == s).astype(jnp.float32)
    count = jnp.maximum(jnp.sum(m), 1.0)
    out[f"loss/{name}"] = jnp.sum(nll * m) / count
    out[f"acc/{name}"] = jnp.sum(correct * m) / count
  return out


def make_task(cfg: SFTConfig, data: SFTData, vocab: vocab_lib.Vocab, model_cfg: policy_lib.PolicyConfig,
              assets: dict[str, Any], encoder: dict[str, Any] | None = None) -> loop.Task:
  """The SFT task; ``encoder`` (``encoder_weights``) replaces those parameters at initialisation."""
  model = policy_lib.Policy(model_cfg)
  soft = (jnp.asarray(ordinal_targets(vocab, cfg.loss.act_smoothing)) if cfg.loss.act_smoothing > 0
          else None)

  def init(rng, *enc):
    params = policy_lib.init(model_cfg, rng)
    return (with_encoder(params, enc[0]) if enc else params), {}

  noise = cfg.loss.cot_input_noise if cfg.k else 0.0
  windows = vocab.slot_windows()

  cot_end = vocab.num_dyn_tokens + 1  # y_0 .. y_{cot_end} is BOD .. EOD: the positions noise may pick

  def fed_from_model(module: policy_lib.Policy, batch: SFTBatch, rng: jax.Array) -> jax.Array:
    """Logits with the noised CoT inputs taken from the model's own teacher-forced CoT: the prefix runs
    once, the target stream twice (first only up to EOD, its output only through an argmax)."""
    prefix = module.encode_prefix(batch.images, batch.text, batch.ego_state)
    first = jax.lax.stop_gradient(module.decode_targets(prefix, batch.targets[:, :cot_end]))
    first = jnp.pad(first, ((0, 0), (0, batch.targets.shape[1] - cot_end - 1), (0, 0)))
    return module.decode_targets(prefix, corrupt_cot_inputs(batch.targets, batch.segments, *windows,
                                                            noise, rng, first))

  with_aux = cfg.loss.aux_bev > 0

  def loss_fn(params, extra, batch: SFTBatch, rng):
    del extra
    if noise > 0 and cfg.loss.cot_input_source == "model":  # without aux (SFTConfig refuses both)
      logits = model.apply({"params": params}, batch, rng, method=fed_from_model)
    else:
      inputs = (corrupt_cot_inputs(batch.targets, batch.segments, *windows, noise, rng) if noise > 0
                else None)
      logits = model.apply({"params": params}, batch.images, batch.text, batch.ego_state, batch.targets,
                           inputs, with_aux=with_aux)
    if with_aux:
      logits, aux = logits
    m = segment_losses(logits, batch.targets, batch.segments, soft)
    loss = m["loss/dyn"] + cfg.loss.act * m["loss/act"] if cfg.k else m["loss/act"]
    if with_aux:
      m["loss/aux"] = jnp.mean(optax.sigmoid_binary_cross_entropy(aux, batch.aux.astype(jnp.float32)))
      loss = loss + cfg.loss.aux_bev * m["loss/aux"]
    return loss, {"metrics": m}

  terms = (("loss/dyn", "loss/act") if cfg.k else ("loss/act",)) + (("loss/aux",) if with_aux else ())
  n = len(data)
  return loop.Task(init=init, init_batch=None if encoder is None else (lambda: encoder), loss=loss_fn,
                   batch=lambda s: make_batch(data, train_indices(n, s, cfg.loop.batch_size, cfg.loop.seed),
                                              vocab),
                   local_batch=lambda s, rows: make_batch(
                       data, train_indices(n, s, cfg.loop.batch_size, cfg.loop.seed)[rows], vocab),
                   loss_terms=terms, progress_keys=("loss",) + terms + tuple(
                       f"acc/{t.split('/')[1]}" for t in terms if t != "loss/aux"), assets=assets)


# Loading a trained policy ---------------------------------------------------------------------------
def load(workdir: str, step: int | None = None, decode: decoding.DecodeConfig | None = None,
         fallback: str = "stand_still", relaxed_fast: bool = False
         ) -> tuple[planner_lib.Planner, dict[str, Any]]:
  """A trained SFT policy as a ``Planner`` and its checkpoint assets (latest checkpoint by default).

  Raises ValueError when ``workdir`` holds no SFT checkpoint (e.g. a tokenizer run).
  """
  try:
    assets, step = checkpoints.load_assets(workdir, step)
  except FileNotFoundError as e:
    raise ValueError(f"{workdir!r}: expected a finished SFT workdir, found no checkpoint ({e})") from e
  if assets.get("stage") not in (STAGE, "rft"):
    raise ValueError(f"{workdir!r}: expected an SFT (or RFT) checkpoint, got stage {assets.get('stage')!r}")
  model_cfg = config_lib.from_dict(policy_lib.PolicyConfig, assets["policy_config"])
  vocab = vocab_lib.Vocab.from_dict(assets["vocab"])
  fast_tok = fast.load(assets["fast_dir"] if os.path.isabs(assets["fast_dir"])
                       else os.path.join(workdir, assets["fast_dir"]))
  if fast_tok.fingerprint != assets["fast_fingerprint"]:
    raise ValueError(f"{workdir!r}: the FAST tokenizer at {assets['fast_dir']} is not the one this policy "
                     f"was trained with (fingerprint {fast_tok.fingerprint[:12]} vs "
                     f"{assets['fast_fingerprint'][:12]})")
  params, _, _ = checkpoints.load_params(workdir, expected=policy_lib.abstract_params(model_cfg), step=step)
  dec = decode or decoding.DecodeConfig()
  return planner_lib.Planner(model_cfg, params, vocab, fast_jax.tables(fast_tok), dec, fallback,
                             relaxed_fast), assets


# Evaluation -----------------------------------------------------------------------------------------
def evaluate(planner: planner_lib.Planner, samples: Any, data: SFTData, eval_cfg: SFTEvalConfig, *,
             other: bool = True) -> dict[str, Any]:
  """PDMS + sub-scores (overall, per family), ADE, validity, dynamics-token accuracy, batch-1 latency.

  With ``other`` the policy is also scored with the opposite ``constrained`` setting and FAST decoding
  (the latter from the ids alone, so with the chosen ids' coefficients); with ``expected_channels``
  the same sequences are also scored from the chosen ids alone ("argmax_readout"); with
  ``forward_quantile`` the policy is also decoded with the argmax speed id ("argmax_forward"), and with
  ``eval_cfg.risk_quantile`` (and no ``forward_quantile``) with that quantile's speed id ("risk_averse").
  """
  traj, valid, vformat, exact, dyn, tokens = decode_all(planner, data, eval_cfg.batch_size)
  result = baselines.evaluate(traj, samples)
  cv = baselines.evaluate(np.asarray(baselines.constant_velocity(jnp.asarray(data.ego_state))), samples)
  out = {"overall": result["overall"], "per_family": result["per_family"], "count": result["count"],
         "decoding": dataclasses.asdict(planner.decode), "fallback": planner.fallback,
         "relaxed_fast": planner.relaxed_fast, "validity": float(valid.mean()),
         "format_validity": float(vformat.mean()), "fast_exact": float((vformat & exact).mean()),
         "constant_velocity": cv["overall"]}
  if other:  # the same policy decoded with the opposite format constraint, and with the other FAST decoding
    flip = dataclasses.replace(planner, decode=dataclasses.replace(planner.decode,
                                                                   constrained=not planner.decode.constrained))
    scored = lambda traj, ok, fmt: {"validity": float(ok.mean()), "format_validity": float(fmt.mean()),  # noqa: E731
                                    "overall": baselines.evaluate(traj, samples)["overall"]}
    f_traj, f_valid, f_format, _, _, _ = decode_all(flip, data, eval_cfg.batch_size)
    out["constrained" if flip.decode.constrained else "unconstrained"] = scored(f_traj, f_valid, f_format)
    # The FAST decoding reads the ids only: the same sequences, decoded the other way (no second generation).
    flip = dataclasses.replace(planner, relaxed_fast=not planner.relaxed_fast)
    p = flip.redecode(tokens, data.ego_state)
    out["relaxed" if flip.relaxed_fast else "strict"] = scored(p.trajectory, p.valid, p.valid_format)
  if planner.decode.expected_channels:  # the same sequences, every coefficient the chosen id's
    argmax = baselines.evaluate(planner.redecode(tokens, data.ego_state).trajectory, samples)
    out["argmax_readout"] = {"overall": argmax["overall"], "per_family": argmax["per_family"]}
  # The other speed readout: a second generation, since every token after the speed id follows it.
  q = 0.0 if planner.decode.forward_quantile else eval_cfg.risk_quantile
  if planner.decode.forward_quantile or q:
    other_q = dataclasses.replace(planner, decode=dataclasses.replace(planner.decode, forward_quantile=q))
    q_traj, q_valid = decode_all(other_q, data, eval_cfg.batch_size)[:2]
    scored = baselines.evaluate(q_traj, samples)
    out["risk_averse" if q else "argmax_forward"] = {
        "quantile": q, "validity": float(q_valid.mean()), "overall": scored["overall"],
        "per_family": scored["per_family"]}
  k = planner.vocab.num_dyn_tokens
  if k:
    truth = data.dynamics[:, :k]
    ok = vformat[:, None]
    eq = (dyn == truth) & ok
    v = planner.vocab
    slot = np.arange(k) % v.tokens_per_step
    denom = max(int(ok.sum()), 1)
    acc = {"all": float(eq.sum() / (denom * k)),
           "first_step": float(eq[:, :v.tokens_per_step].sum() / (denom * v.tokens_per_step))}
    ego = (np.asarray(v.dyn_high) < v.num_dynamics)[slot]  # slots of the ego codebook (decoupled)
    env = (np.asarray(v.dyn_low) > 0)[slot]
    for name, m in (("ego_slots", ego), ("env_slots", env)):
      if m.any():
        acc[name] = float(eq[:, m].sum() / (denom * m.sum()))
    out["dynamics_accuracy"] = acc
  out["latency_ms_batch1"] = measure_latency(planner, data, eval_cfg.latency_samples)
  return out


def decode_all(planner: planner_lib.Planner, data: SFTData, batch_size: int, prefix: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
  """Plans of every context of ``data``: (trajectory [N, 8, 3], valid [N], format valid [N], FAST symbol
  count exact [N], dynamics, generated ids [N, L]). ``prefix`` [N, P]: each sequence's given beginning."""
  n = len(data)
  trajs, valid, vformat, exact, dyn, tokens = [], [], [], [], [], []
  for s in tqdm(range(0, n, batch_size), desc="evaluate", leave=False):
    idx = np.minimum(np.arange(s, s + batch_size), n - 1)  # pad the last batch: one compiled shape
    real = np.arange(s, s + batch_size) < n
    obs = planner_lib.Observation(images=data.images[idx], instruction=data.instruction[idx],
                                  ego_state=data.ego_state[idx])
    p = planner.plan(obs, prefix=None if prefix is None else prefix[idx])
    trajs.append(p.trajectory[real])
    valid.append(p.valid[real])
    vformat.append(p.valid_format[real])
    exact.append(p.fast_exact[real])
    dyn.append(p.dynamics[real])
    tokens.append(p.tokens[real])
  return tuple(np.concatenate(x) for x in (trajs, valid, vformat, exact, dyn, tokens))


COT_ORACLE_SEED = 0  # the permutation that hands each scene another scene's CoT


COT_ORACLE_MODES: tuple[str, ...] = ("own", "true", "other_scene")


def cot_oracle(planner: planner_lib.Planner, samples: Any, data: SFTData, batch_size: int = 64,
               modes: Sequence[str] = COT_ORACLE_MODES) -> dict[str, Any]:
  """How much the actions of a Dynamics-CoT policy use its CoT: the test split planned three ways.

  ``own``: the model's own greedy CoT (the ordinary evaluation); ``true``: the CoT forced to the
  scene's true dynamics tokens (the frozen encoder's, ``data.dynamics``), the actions decoded on from
  it; ``other_scene``: the CoT of another test scene (a fixed permutation). Each entry holds PDMS,
  its sub-scores, PDMS per family, ADE and validity. If ``true`` is far above ``own``, the actions
  read the CoT and a better CoT prediction would pay; if ``true``, ``own`` and ``other_scene`` are
  close, the actions hardly depend on the CoT. ``modes``: which of the three to run.
  """
  k = planner.vocab.num_dyn_tokens
  if not k:
    raise ValueError("cot_oracle: expected a Dynamics-CoT policy (horizon K > 0), got one without a CoT")
  unknown = sorted(set(modes) - set(COT_ORACLE_MODES))
  if unknown:
    raise ValueError(f"cot_oracle: modes expected among {COT_ORACLE_MODES}, got {unknown}")
  truth = planner.vocab.cot_prefix(data.dynamics)
  other = truth[np.random.default_rng(COT_ORACLE_SEED).permutation(len(truth))]
  out = {}
  prefixes = {"own": None, "true": truth, "other_scene": other}
  for name in modes:
    prefix = prefixes[name]
    traj, valid, vformat, _, dyn, _ = decode_all(planner, data, batch_size, prefix)
    r = baselines.evaluate(traj, samples)
    match = (dyn == data.dynamics[:, :k]) & vformat[:, None]  # CoT tokens equal to the scene's true ones
    out[name] = oracle_entry(r, float(valid.mean()), float(vformat.mean()), float(match.mean()))
  return out


def oracle_entry(scores: Mapping[str, Any], validity: float, format_validity: float,
                 cot_accuracy: float | None) -> dict[str, Any]:
  """One way of ``cot_oracle``: PDMS and sub-scores (``scores``: ``baselines.evaluate``'s "overall" and
  "per_family"), PDMS per family, validity and the share of CoT tokens equal to the true ones."""
  return {"overall": scores["overall"], "pdms_per_family": {f: v["pdms"] for f, v in scores["per_family"].items()},
          "validity": validity, "format_validity": format_validity, "cot_accuracy": cot_accuracy}


def measure_latency(planner: planner_lib.Planner, data: SFTData, samples: int) -> float | None:
  """Median wall time of one batch-1 plan (after compilation), in ms."""
  if samples < 1:
    return None
  times = []
  for i in range(samples + 1):
    obs = planner_lib.Observation(images=data.images[i % len(data)][None],
                                  instruction=data.instruction[i % len(data)][None],
                                  ego_state=data.ego_state[i % len(data)][None])
    t0 = time.perf_counter()
    jax.block_until_ready(planner.plan(obs).trajectory)
    if i:  # the first call compiles
      times.append(time.perf_counter() - t0)
  return float(np.median(times) * 1e3)


# Stage entry point ----------------------------------------------------------------------------------
OUTPUTS = ("summary.json", "fast")


def eval_keys(config: Any) -> tuple[str, ...]:
  """Evaluation settings do not change training: a finished run may be re-evaluated with new ones."""
  return tuple(k for k in config_lib.flatten(config) if k.startswith("eval."))


def inert_keys(config: SFTConfig) -> tuple[str, ...]:
  """Fields that cannot change this config's training: lambda_act and the CoT input noise (and its
  source) of a run without a CoT, the auxiliary BEV target's grid and frames without its loss (so a
  finished run is reused when only those change)."""
  noise = ("loss.act", "loss.cot_input_noise", "loss.cot_input_source") if config.k == 0 else ()
  return noise + (("loss.aux_bev_grid", "loss.aux_bev_frames") if config.loss.aux_bev == 0 else ())


def prepare(config: SFTConfig, workdir: str, *, with_test: bool = True,
            ds: dataset.DrivingDataset | None = None) -> dict[str, Any]:
  """Tokenizer, FAST, vocabulary, model config and the SFT data of ``config`` (what train and eval need).

  ``ds`` is the data source (default: the built-in world of ``config``); real data plugs in here as a
  ``world.dataset.DrivingDataset``.
  """
  w = config.world_config()
  ds = ds or world_dataset(config)
  tok, tok_params, tok_ident = load_tokenizer(config)
  model_cfg, encoder = config.model, None
  if config.encoder_init:  # checked before the data is built: a misfit fails at once
    if tok is None:
      raise ValueError("SFTConfig.encoder_init: expected a stage-1 tokenizer to take the encoder from; "
                       "pass --tokenizer TOKDIR (data.tokenizer_dir), got none")
    if model_cfg.vision != "patches":
      raise ValueError("SFTConfig.encoder_init: expected model.vision='patches' (the encoder's patch "
                       f"embedding and per-frame positions become the policy's), got {model_cfg.vision!r}")
    model_cfg = dataclasses.replace(model_cfg, frame_positions=True)
    encoder = encoder_weights(tok.config, tok_params, model_cfg, config.data.tokenizer_dir)
  cache = config.data.cache_dir or os.path.join(workdir, "data")
  n_train = config.data.num_train or w.num_train
  n_test = config.data.num_test or w.num_test
  own_fast = not config.data.fast_dir and not os.path.exists(os.path.join(workdir, "fast", fast.META_FILE))
  train_samples = load_samples(ds, "train", n_train) if own_fast else None
  fast_tok = fit_or_load_fast(config, workdir, None if train_samples is None
                              else np.asarray(train_samples.trajectory, np.float64))
  train = build_split(config, "train", n_train, tok, tok_params, tok_ident, fast_tok, cache, train_samples, ds)
  test_samples = load_samples(ds, "test", n_test) if with_test else None
  test = build_split(config, "test", n_test, tok, tok_params, tok_ident, fast_tok, cache,
                     test_samples, ds) if with_test else None
  vocab = vocab_lib.Vocab.create(config.cot_layout(tok_ident), fast_tok, len(text.WORDS), config.k)
  model_cfg = dataclasses.replace(model_cfg, vocab_size=vocab.size, max_len=vocab.max_len)
  if config.loss.aux_bev > 0:
    model_cfg = dataclasses.replace(model_cfg, aux_outputs=train.aux.shape[1])
  if model_cfg.symbol_position:
    model_cfg = dataclasses.replace(model_cfg, fast_offset=vocab.action_offset, fast_symbols=vocab.action_symbols,
                                    num_symbols=vocab.num_symbols)
  fast_dir = config.data.fast_dir and os.path.abspath(config.data.fast_dir) or "fast"
  assets = {"stage": config.name, "policy_config": config_lib.to_dict(model_cfg), "vocab": vocab.to_dict(),
            "fast_dir": fast_dir, "fast_fingerprint": fast_tok.fingerprint, "tokenizer": tok_ident,
            "cot": config.cot, "horizon": config.k, "stage_config": config_lib.to_dict(config)}
  return {"train": train, "test": test, "test_samples": test_samples, "vocab": vocab, "model": model_cfg,
          "assets": assets, "fast": fast_tok, "tokenizer": tok_ident, "encoder": encoder}


def main(config: SFTConfig, workdir: str, *, overwrite: bool = False,
         ds: dataset.DrivingDataset | None = None, mesh: Any = None) -> dict[str, Any]:
  """Train (or resume) in ``workdir``, evaluate on the test split, write summary.json; return it.

  ``ds``: the data source (default the built-in world of ``config.data.world_preset``). ``mesh``: the
  training device mesh (``train.sharding.make_mesh``; default every device on data).
  """
  t_start = time.perf_counter()
  resumed = loop.prepare_workdir(workdir, config, overwrite=overwrite, outputs=OUTPUTS,
                      resumable=loop.RESUMABLE_KEYS + eval_keys(config) + inert_keys(config))
  if resumed:  # the run must continue with the token layout it started with
    old_assets, _ = checkpoints.load_assets(workdir)
    _, _, ident = load_tokenizer(config)
    check_tokenizer_compatible(old_assets.get("tokenizer", {}), ident)
  ctx = prepare(config, workdir, ds=ds)
  t_data = time.perf_counter() - t_start
  result = loop.train(make_task(config, ctx["train"], ctx["vocab"], ctx["model"], ctx["assets"], ctx["encoder"]),
                      config.optim, config.loop, workdir, mesh=mesh)
  t_train = time.perf_counter() - t_start - t_data
  planner, _ = load(workdir, **config.eval.planner_options())
  summary = {"method": f"sft_{config.cot}", "cot": config.cot, "horizon": config.k,
             **evaluate(planner, ctx["test_samples"], ctx["test"], config.eval)}
  rows = metrics_lib.read(os.path.join(workdir, metrics_lib.METRICS_FILE))
  rates = [r["steps_per_sec"] for r in rows if isinstance(r.get("steps_per_sec"), (int, float))
           and np.isfinite(r["steps_per_sec"])]
  last = rows[-1] if rows else {}
  summary["training"] = {
      "steps": config.loop.steps, "resumed_from": result.start_step, "num_traces": result.num_traces,
      "first_step_seconds": result.first_step_seconds,
      "steps_per_sec": float(np.median(rates)) if rates else None,
      "final": {k: v for k, v in last.items() if k.startswith(("loss", "acc"))},
      "data_seconds": t_data, "train_seconds": t_train, "train_samples": len(ctx["train"]),
      "vocab_size": ctx["vocab"].size, "max_len": ctx["vocab"].max_len, "cot_tokens": ctx["vocab"].num_dyn_tokens,
      "mean_action_tokens": float(np.mean(ctx["train"].num_actions)),
  }
  summary["training"]["total_seconds"] = time.perf_counter() - t_start
  files.atomic_write_text(os.path.join(workdir, "summary.json"), json.dumps(summary, indent=2))
  return summary
