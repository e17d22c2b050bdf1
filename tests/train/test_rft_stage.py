"""GRPO: advantage math, the k3 KL, the objective against a hand computation, zero gradients for
equal rewards, vmapped vs looped rollouts, NaN handling, and the stage end to end on the tiny world."""

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynvla_jax.models import policy as policy_lib
from dynvla_jax.policy import decoding
from dynvla_jax.stages import rft, sft
from dynvla_jax.train import loop, metrics, sharding

SFT = {"num_train": "32", "num_test": "8", "log_every": "2", "ckpt_every": "2", "progress": "false",
       "eval.batch_size": "8", "latency_samples": "0", "loop.steps": "2", "cot": "none"}
RFT = {"num_train": "16", "num_test": "8", "log_every": "1", "ckpt_every": "2", "progress": "false",
       "eval.batch_size": "8", "group": "3"}


def test_group_advantages():
  r = jnp.asarray([[1.0, 2.0, 3.0], [0.5, 0.5, 0.5]])
  adv, same = rft.group_advantages(r, eps=1e-4)
  std = np.std([1.0, 2.0, 3.0])
  np.testing.assert_allclose(np.asarray(adv[0]), np.array([-1.0, 0.0, 1.0]) / (std + 1e-4), rtol=1e-6)
  assert np.asarray(same).tolist() == [False, True] and np.all(np.asarray(adv[1]) == 0.0)


def test_k3_kl_is_nonnegative_and_zero_at_equality():
  rng = np.random.default_rng(0)
  a, b = jnp.asarray(rng.normal(size=1000) * 3), jnp.asarray(rng.normal(size=1000) * 3)
  assert float(jnp.min(rft.k3_kl(a, b))) >= 0.0
  assert float(jnp.max(jnp.abs(rft.k3_kl(a, a)))) == 0.0


def test_objective_equals_a_hand_computation():
  logp = jnp.log(jnp.asarray([[0.5, 0.25, 0.9], [0.2, 0.55, 0.3]]))
  old = jnp.log(jnp.asarray([[0.4, 0.25, 0.1], [0.2, 0.5, 0.3]]))
  ref = jnp.log(jnp.asarray([[0.5, 0.5, 0.9], [0.1, 0.6, 0.3]]))
  adv = jnp.asarray([2.0, -1.0])
  mask = jnp.asarray([[1, 1, 0], [1, 1, 1]])
  loss, aux = rft.grpo_objective(logp, old, ref, adv, mask, clip_eps=0.2, beta=0.1)
  # Sequence 0 (tokens 0, 1): rho = 1.25 -> clipped at 1.2 for A = 2: min(2.5, 2.4) = 2.4; rho = 1: 2.
  #   KL: d = log(0.5/0.5) = 0 -> 0; d = log(0.5/0.25) = log 2 -> 2 - log 2 - 1.
  kl01 = 2.0 - np.log(2.0) - 1.0
  seq0 = ((2.4 - 0.0) + (2.0 - 0.1 * kl01)) / 2
  # Sequence 1 (A = -1): rho = 1: -1; rho = 1.1 (inside the clip): -1.1; rho = 1: -1.
  #   KL: d = log(0.1/0.2) -> 0.5 + log 2 - 1; d = log(0.6/0.55) -> 0.6/0.55 - log(0.6/0.55) - 1; d = 0.
  kl10 = 0.5 + np.log(2.0) - 1.0
  kl11 = 0.6 / 0.55 - np.log(0.6 / 0.55) - 1.0
  seq1 = ((-1.0 - 0.1 * kl10) + (-1.1 - 0.1 * kl11) + (-1.0)) / 3
  np.testing.assert_allclose(float(loss), -(seq0 + seq1) / 2, rtol=1e-5)
  np.testing.assert_allclose(float(aux["kl"]), (kl01 + kl10 + kl11) / 5, rtol=1e-5)
  np.testing.assert_allclose(float(aux["clip_fraction"]), 1 / 5, rtol=1e-6)  # only rho = 1.25 is outside


@pytest.fixture(scope="module")
def ds(tiny_world):
  return tiny_world


@pytest.fixture(scope="module")
def sft_dir(tmp_path_factory, ds):
  wd = str(tmp_path_factory.mktemp("sft"))
  sft.main(sft.get_config("tiny", **SFT), wd, ds=ds)
  return wd


@pytest.fixture(scope="module")
def setup(sft_dir, ds):
  planner, _ = sft.load(sft_dir)
  ctx = rft.Contexts.from_samples(sft.load_samples(ds, "test", 4))
  batch = jax.tree.map(jnp.asarray, ctx.batch(np.arange(4), planner.vocab))
  return planner, batch


@pytest.fixture(scope="module")
def group_rollout(setup):
  """One compiled GRPO rollout (G = 3 samples per context, reference = the policy) and its outputs for key 1;
  the tests below share it (the rollout with its PDM scoring is the slowest program here to compile)."""
  planner, batch = setup
  grpo = rft.GRPOConfig(group=3)
  model = policy_lib.Policy(planner.config)
  fn = jax.jit(lambda p, b, k: rft.rollout(model, planner.vocab, planner.tables, grpo, p, p, b, k))
  roll, m = fn(planner.params, batch, jax.random.key(1))
  return grpo, model, roll, m


def test_equal_rewards_and_no_kl_give_zero_gradient(setup, group_rollout):
  planner, batch = setup
  grpo, model, roll, _ = group_rollout
  grpo = dataclasses.replace(grpo, beta=0.0)
  adv, _ = rft.group_advantages(jnp.full((4, 3), 0.7), grpo.adv_eps)
  roll = {**roll, "adv": adv.reshape(-1)}

  @jax.jit  # both gradients in one program (run op by op, the two backward passes took ~45 s)
  def grads(p):
    grad = lambda g: jax.grad(lambda q: rft.make_loss(model, g)(q, roll, batch)[0])(p)
    return grad(grpo), grad(dataclasses.replace(grpo, beta=1.0))

  no_kl, with_kl = grads(planner.params)
  assert max(float(jnp.max(jnp.abs(g))) for g in jax.tree.leaves(no_kl)) == 0.0
  # KL at equality has zero gradient too (d = 0 is its minimum): the reference is the policy itself.
  assert max(float(jnp.max(jnp.abs(g))) for g in jax.tree.leaves(with_kl)) < 1e-6


def test_vmapped_rollouts_equal_looped_rollouts(setup, group_rollout):
  planner, batch = setup
  grpo, model, roll, m = group_rollout
  keys = jax.random.split(jax.random.key(1), 3)
  tokens = np.asarray(roll["tokens"]).reshape(4, 3, -1)
  # Compiled once (op by op, each of the three decodes compiled ~150 kernels on its own).
  generate = jax.jit(lambda k: decoding.generate(model, planner.params, planner.vocab, batch.images, batch.text,
                                                 batch.ego_state, k, grpo.decode_config()))
  for g in range(3):
    np.testing.assert_array_equal(tokens[:, g], np.asarray(generate(keys[g]).tokens))
  assert 0.0 <= float(m["reward/format"]) <= 1.0 and float(m["reward/non_finite"]) == 0.0


def test_nan_plans_score_zero_and_are_counted(setup):
  _, batch = setup
  traj = jnp.zeros((4, 2, 8, 3)).at[0, 1].set(jnp.nan)
  ok = jnp.ones((4, 2), bool)
  score = jax.jit(lambda t, b: rft.score_rewards(t, ok, ok, b, rft.GRPOConfig(group=2)))
  r, r_traj, r_fmt, finite = score(traj, batch)
  assert not bool(finite[0, 1]) and float(r_traj[0, 1]) == 0.0 and float(r[0, 1]) == 1.0  # format only
  assert bool(jnp.all(jnp.isfinite(r))) and int(jnp.sum(~finite)) == 1


def test_rollout_decoding_follows_the_grpo_settings():
  cfg = rft.get_config("small", **{"grpo.constrained": "true", "grpo.top_p": "0.9"})
  assert cfg.grpo.decode_config() == decoding.DecodeConfig(temperature=1.5, top_p=0.9, constrained=True)
  assert not rft.get_config("small").grpo.decode_config().constrained
  split = rft.get_config("small", **{"grpo.cot_temperature": "1.0"}).grpo
  assert split.for_policy(2).decode_config() == decoding.DecodeConfig(temperature=1.5, cot_temperature=1.0)
  assert split.for_policy(0).decode_config().cot_temperature is None  # no CoT: one temperature
  with pytest.raises(ValueError, match=r"GRPOConfig.cot_temperature: expected a float in \[0, 10\]"):
    rft.GRPOConfig(cot_temperature=-1.0)


def test_a_policy_without_cot_samples_at_its_own_temperature():
  grpo = rft.GRPOConfig(temperature=1.5, temperature_without_cot=2.0)
  assert grpo.for_policy(0) == rft.GRPOConfig(temperature=2.0)  # resolved: the recorded config says 2.0
  assert grpo.for_policy(2) == rft.GRPOConfig(temperature=1.5)
  assert rft.GRPOConfig(temperature=1.5).for_policy(0).temperature == 1.5  # 0: the common temperature
  with pytest.raises(ValueError, match=r"GRPOConfig.temperature_without_cot: expected a float in \[0, 10\]"):
    rft.GRPOConfig(temperature_without_cot=-1.0)


def test_stage_trains_evaluates_resumes_and_checks_its_input(tmp_path, sft_dir, ds):
  wd = str(tmp_path / "rft")
  own_t = {"grpo.temperature_without_cot": "1.25"}  # the SFT run has no CoT: its rollouts sample at 1.25
  cfg = rft.get_config("tiny", **RFT, **own_t, **{"loop.steps": "2", "sft_dir": sft_dir})
  s1 = rft.main(cfg, wd, ds=ds)
  assert s1["training"]["num_traces"] == 1 and s1["method"] == "rft_none"
  assert s1["rollouts"]["temperature"] == 1.25
  recorded = json.load(open(os.path.join(wd, "config.json")))["grpo"]
  assert recorded["temperature"] == 1.25 and recorded["temperature_without_cot"] == 0.0
  assert s1["count"] == 8 and "sft" in s1 and np.isfinite(s1["overall"]["pdms"])
  # The starting policy scored here (this data source is passed in, so it is scored afresh) is what the
  # SFT run's own summary holds, which RFT on the SFT run's own data reuses (rft.sft_evaluation).
  own = json.load(open(os.path.join(sft_dir, "summary.json")))
  assert s1["sft"]["overall"] == pytest.approx(own["overall"], rel=1e-6)
  assert s1["sft"]["validity"] == own["validity"]
  assert {"reward/format", "grpo/kl"} <= set(s1["rollouts"]) and s1["rollouts"]["grpo/kl"] >= 0
  rows = metrics.read(os.path.join(wd, metrics.METRICS_FILE))
  for k in ("reward/mean", "reward/pdms", "reward/format", "grpo/kl", "grpo/clip_fraction",
            "groups/zero_advantage", "grpo/entropy", "reward/non_finite"):
    assert k in rows[0], k
  planner, assets = sft.load(wd)
  assert assets["stage"] == "rft" and os.path.exists(os.path.join(wd, "fast", "fast_tokenizer.json"))
  s2 = rft.main(rft.get_config("tiny", **RFT, **own_t, **{"loop.steps": "4", "sft_dir": sft_dir}), wd, ds=ds)
  assert s2["training"]["resumed_from"] == 2
  json.load(open(os.path.join(wd, "summary.json")))
  with pytest.raises(ValueError, match="expected a stage 'sft' checkpoint"):
    rft.main(rft.get_config("tiny", **RFT, sft_dir=wd), str(tmp_path / "bad"), ds=ds)
  with pytest.raises(ValueError, match="needs a finished SFT workdir"):
    rft.main(rft.get_config("tiny", **RFT), str(tmp_path / "bad2"), ds=ds)


def test_the_sft_runs_own_scores_are_reused_only_when_they_are_what_rft_would_compute(sft_dir):
  _, _, sft_cfg = rft.load_sft(sft_dir)
  own = json.load(open(os.path.join(sft_dir, "summary.json")))
  eval_cfg = rft.get_config("tiny", **RFT, sft_dir=sft_dir).eval
  assert rft.sft_evaluation(sft_dir, sft_cfg, eval_cfg, 8) == own
  timed = dataclasses.replace(eval_cfg, latency_samples=5)  # the latency count changes no score
  assert rft.sft_evaluation(sft_dir, sft_cfg, timed, 8) == own
  assert rft.sft_evaluation(sft_dir, sft_cfg, eval_cfg, 16) is None  # other test samples
  for other in (dataclasses.replace(eval_cfg, constrained=True), dataclasses.replace(eval_cfg, temperature=0.7),
                dataclasses.replace(eval_cfg, fallback="brake")):
    assert rft.sft_evaluation(sft_dir, sft_cfg, other, 8) is None
  # A summary written at another step than the latest checkpoint's (a run resumed for more steps and
  # interrupted): not this checkpoint's scores.
  stale = {**own, "training": {**own["training"], "steps": 1}}
  path = os.path.join(sft_dir, "summary.json")
  try:
    with open(path, "w") as f:
      json.dump(stale, f)
    assert rft.sft_evaluation(sft_dir, sft_cfg, eval_cfg, 8) is None
  finally:
    with open(path, "w") as f:
      json.dump(own, f, indent=2)


def test_resume_refuses_an_sft_run_retrained_in_place():
  """An RFT run resumes only from the SFT config it started from (recorded as its ``stage_config``)."""
  from dynvla_jax.train import config as config_lib
  cfg = sft.get_config("tiny", **SFT)
  rec = json.loads(json.dumps(config_lib.to_dict(cfg), default=str))  # as the checkpoint assets hold it
  rft._check_same_sft(rec, cfg, "S")  # the same run
  rft._check_same_sft(None, cfg, "S")  # an RFT run from before the record: not checked
  rft._check_same_sft(rec, sft.get_config("tiny", **{**SFT, "eval.batch_size": "4",
                                                    "data.world_cache_dir": "/elsewhere"}), "S")
  # Without a CoT the CoT input noise does not change the SFT run.
  rft._check_same_sft(rec, sft.get_config("tiny", **SFT, **{"loss.cot_input_noise": "0.5"}), "S")
  older = json.loads(json.dumps(rec))
  del older["loss"]["act_smoothing"]  # recorded before the field existed: it counts at its default
  rft._check_same_sft(older, cfg, "S")
  with pytest.raises(ValueError, match=r"another config .*loop.steps"):
    rft._check_same_sft(rec, sft.get_config("tiny", **{**SFT, "loop.steps": "4"}), "S")
  dyn = sft.get_config("tiny", **{**SFT, "cot": "dynamics", "data.tokenizer_dir": "T"})
  rec_dyn = json.loads(json.dumps(config_lib.to_dict(dyn), default=str))
  with pytest.raises(ValueError, match="loss.cot_input_noise"):
    rft._check_same_sft(rec_dyn, dataclasses.replace(dyn, loss=sft.SFTLossConfig(cot_input_noise=0.5)), "S")


def test_non_finite_loss_stops_with_the_last_good_checkpoint(tmp_path, sft_dir, ds):
  planner, _ = sft.load(sft_dir)
  ctx = rft.Contexts.from_samples(sft.load_samples(ds, "test", 4))
  cfg = rft.get_config("tiny", **RFT)
  poisoned = jax.tree.map(lambda x: np.full(x.shape, np.nan, x.dtype), jax.device_get(planner.params))
  model = policy_lib.Policy(planner.config)
  mesh = sharding.make_mesh()  # as rft.main's: the same program as the stage test's step (a cache hit)
  task = loop.Task(init=lambda rng, p: (p, {"ref": p}), init_batch=lambda: poisoned, loss=None,
                   batch=lambda s: ctx.batch(np.arange(2), planner.vocab),
                   train_step=rft.make_train_step(model, planner.vocab, planner.tables, cfg.grpo, mesh),
                   loss_terms=("loss",))
  with pytest.raises(metrics.NonFiniteLossError, match="loss"):
    loop.train(task, cfg.optim, dataclasses.replace(cfg.loop, steps=2), str(tmp_path / "nan"), mesh=mesh)
  assert not os.path.isdir(os.path.join(tmp_path, "nan", "checkpoints")) or not os.listdir(
      os.path.join(tmp_path, "nan", "checkpoints"))

