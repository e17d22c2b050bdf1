"""Every training stage on 8 simulated CPU devices against one device: meshes (8, 1) and (4, 2) (SFT, RFT: (4, 2)).

Not collected by the suite itself (the name does not start with ``test_``): ``test_multi_device.py``
runs this file in a child pytest with ``XLA_FLAGS=--xla_force_host_platform_device_count=8`` (the flag
must be set before JAX starts, and the rest of the suite stays on one device). By hand::

    XLA_FLAGS=--xla_force_host_platform_device_count=8 python -m pytest -q tests/sharding/multi_device_checks.py

Per stage (tokenizer, SFT, RFT), at a tiny config: one initial train state, placed on each mesh by
``sharding.PARAM_RULES`` (parameters, Adam moments and the RFT reference split over ``fsdp``), runs the
stage's jitted train step on the same batches (split over data x fsdp) as on one device. Losses and
metrics must match within 1e-5 relative, and the final parameters within 1e-5 of their global norm (a
per-element comparison would test noise: the attention key bias has an exactly-zero true gradient,
softmax ignores a constant shift, and Adam turns the rounding noise in that gradient into steps of up
to lr). The RFT rollouts of every step must give the same tokens for the same keys on every mesh. A
checkpoint of each stage's sharded state restores exactly onto another mesh ((2, 4) for SFT and RFT:
4-way FSDP placement is checked there, without compiling every step a third time, which cost a quarter
of this file's time). The train loop itself (fresh run on (4, 2), resumed on (2, 4)) and the ``--mesh``
flag are checked on a small linear task.
"""

import dataclasses
import os

import jax
import numpy as np
import pytest

from dynvla_jax.actions import fast
from dynvla_jax.actions import fast_jax
from dynvla_jax.models import dynamics_tokenizer as dt
from dynvla_jax.models import policy as policy_lib
from dynvla_jax.policy import vocab as vocab_lib
from dynvla_jax.stages import rft
from dynvla_jax.stages import sft
from dynvla_jax.stages import tokenizer as tok_stage
from dynvla_jax.train import checkpoints
from dynvla_jax.train import config as config_lib
from dynvla_jax.train import loop
from dynvla_jax.train import optimizer
from dynvla_jax.train import sharding
from dynvla_jax.train import state as state_lib
from dynvla_jax.world import text
from tests.sharding import linear_task
from tests.sharding.test_multi_device import SAMPLES_ENV  # the parent's tiny batch, as a shard

MESHES = ("data=8", "data=4,fsdp=2")
# SFT and RFT, whose steps take the longest to compile, run on (4, 2) only: it splits the batch over
# `data` and the parameters over `fsdp` at once, which (8, 1) (checked with the tokenizer, the loop and
# the restores) adds nothing to but a third compilation.
POLICY_MESHES = ("data=4,fsdp=2",)
RTOL = 1e-5

pytestmark = pytest.mark.skipif(jax.device_count() != 8, reason="needs 8 (simulated) devices: see the docstring")

# Smallest configs of each stage (batch 8: one example per device on the (8, 1) mesh).
# The tokenizer without its BEV decoder (a second decoder of the image decoder's structure, adding compile
# time but no new sharding case), the perceptual term and the data-dependent codebook init.
TOK = {"bev_branch": "false", "perceptual_kind": "none", "codebook.init": "random", "hidden": "32", "mlp_dim": "64", "action_hidden": "16", "data.source": "synthetic",
       "train_pool": "16", "init_pairs": "16", "decay_steps": "3", "loop.batch_size": "8"}
SFT = {"cot": "none", "model.depth": "1", "num_train": "16", "decay_steps": "3", "loop.batch_size": "8",
       "fast.vocab_size": "128"}


def _one_device() -> jax.sharding.Mesh:
  return sharding.make_mesh(devices=jax.devices()[:1])


def _tree_rel(got, want) -> float:
  """||got - want|| / ||want|| over every leaf of two pytrees."""
  g, w = (np.concatenate([np.ravel(np.asarray(x, np.float64)) for x in jax.tree.leaves(t)]) for t in (got, want))
  return float(np.linalg.norm(g - w) / np.linalg.norm(w))


def _assert_sharded_as_ruled(state: state_lib.TrainState, spec: str) -> None:
  """The state lives where the rule table says, and FSDP really splits the large leaves."""
  mesh = sharding.make_mesh(spec)
  want = sharding.state_shardings(state, mesh)
  for got, w in zip(jax.tree.leaves(state), jax.tree.leaves(want)):
    assert got.sharding.is_equivalent_to(w, got.ndim), (spec, got.sharding, w)
  fsdp = [x for x in jax.tree.leaves(state.params) if sharding.FSDP_AXIS in str(x.sharding.spec)]
  if mesh.shape[sharding.FSDP_AXIS] > 1:
    assert fsdp, spec
    x = fsdp[0]
    assert x.addressable_shards[0].data.size * mesh.shape[sharding.FSDP_AXIS] == x.size
  else:
    assert not fsdp


def _restore_on_other_mesh(workdir: str, state: state_lib.TrainState, spec: str, step: int = 4) -> None:
  """The sharded checkpoint ``step`` in ``workdir`` restores exactly onto mesh ``spec``'s shardings."""
  mesh = sharding.make_mesh(spec)
  abstract = state_lib.abstract_state(state, sharding.state_shardings(state, mesh))
  ck = checkpoints.Checkpointer(workdir)
  try:
    restored = ck.restore_state(step, abstract)
  finally:
    ck.close()
  for got, want in zip(jax.tree.leaves(restored), jax.tree.leaves(state)):
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
  _assert_sharded_as_ruled(restored, spec)


@pytest.fixture(scope="module")
def samples(tiny_world_cfg):
  """The tiny world's first 16 test samples: the parent's ``tiny_batch`` when it passed them as a shard
  (``test_multi_device.SAMPLES_ENV``), else generated in this process."""
  from dynvla_jax.world import dataset

  path = os.environ.get(SAMPLES_ENV)
  if path:
    return dataset.load_shard(path)
  return jax.device_get(dataset.generate(tiny_world_cfg, "test", 0, 16))


def test_world_generation_sharded_matches_one_device(samples, tiny_world_cfg):
  """With 8 host devices the world generator shards the scene axis; the samples equal the parent's
  one-device ones (images and BEV exactly, floats up to codegen rounding: XLA compiles the per-device
  shape differently)."""
  from dynvla_jax.world import dataset

  if not os.environ.get(SAMPLES_ENV):
    pytest.skip(f"needs the one-device samples of the parent suite (${SAMPLES_ENV})")
  assert jax.local_device_count() == 8 and tiny_world_cfg.gen_batch % 8 == 0
  got = dataset.generate(tiny_world_cfg, "test", 0, 16)
  np.testing.assert_array_equal(got.images, samples.images)
  np.testing.assert_array_equal(got.bev, samples.bev)
  np.testing.assert_allclose(got.trajectory, samples.trajectory, atol=1e-5)
  np.testing.assert_allclose(got.scene.agent_box, samples.scene.agent_box, atol=1e-4)


@pytest.fixture(scope="module")
def policy_setup(samples):
  """A FAST tokenizer on the samples' plans, the vocabulary without CoT, the SFT config and data."""
  cfg = sft.get_config("tiny", **SFT)
  fast_tok = fast.fit(np.asarray(samples.trajectory, np.float64), cfg.fast)
  vocab = vocab_lib.Vocab.create(dt.TokenizerConfig(), fast_tok, len(text.WORDS), cfg.k)
  model_cfg = dataclasses.replace(cfg.model, vocab_size=vocab.size, max_len=vocab.max_len)
  return cfg, fast_tok, vocab, model_cfg


def _steps_on_meshes(init_state: state_lib.TrainState, make_step, batches, out_extra=None, meshes=MESHES):
  """Run ``make_step(mesh)``: (state, batch, rng) -> ((state, metrics), extra) over ``batches`` on one device
  and on each of ``meshes``, each from the same initial state placed by the rule table; -> {mesh: (state,
  outputs)}.

  A ``make_step`` that returns one function for every mesh lets JAX trace it once (only the lowering and
  compilation depend on the shardings).
  """
  host = jax.device_get(init_state)
  out = {}
  for spec in ("one",) + meshes:
    mesh = _one_device() if spec == "one" else sharding.make_mesh(spec)
    shardings = sharding.state_shardings(host, mesh)
    state = jax.device_put(host, shardings)
    fn = jax.jit(make_step(mesh), out_shardings=((shardings, sharding.replicated(mesh)),
                                                 None if out_extra is None else sharding.batch_sharding(mesh)))
    outputs = []
    for b in batches:
      (state, m), extra = fn(state, sharding.shard_batch(b, mesh), jax.random.key(1))
      outputs.append((jax.device_get(m), jax.device_get(extra)))
    out[spec] = (state, outputs)
  return out


def _check_against_one_device(runs, keys=("loss",)) -> None:
  want_state, want = runs["one"]
  for spec in (s for s in runs if s != "one"):
    state, got = runs[spec]
    for (m, _), (m1, _) in zip(got, want):
      for k in keys:
        np.testing.assert_allclose(m[k], m1[k], rtol=RTOL, atol=1e-7, err_msg=f"{spec} {k}")
    rel = _tree_rel(jax.device_get(state.params), jax.device_get(want_state.params))
    assert rel < RTOL, (spec, rel)
    _assert_sharded_as_ruled(state, spec)


def _save(workdir: str, state: state_lib.TrainState) -> int:
  ck = checkpoints.Checkpointer(workdir, async_save=False)
  step = int(state.step)
  ck.save(step, state, state.params, {})
  ck.close()
  return step


def test_tokenizer_meshes_match_one_device(tmp_path):
  cfg = tok_stage.get_config("tiny", **TOK)
  task = tok_stage.make_task(cfg, tok_stage.synthetic_clips(cfg.world_config(), 16, seed=0))
  rows = slice(2, 6)  # a host's share of a batch: the same rows, built without the others
  for got, want in zip(jax.tree.leaves(task.local_batch(3, rows)), jax.tree.leaves(task.batch(3))):
    np.testing.assert_array_equal(got, want[rows])
  tx = optimizer.make(cfg.optim, 3)
  one = _one_device()
  init, _ = state_lib.init_train_state(task.init, tx, jax.random.key(0), one)
  step = state_lib.make_train_step(task.loss, tx, post_update=task.post_update)

  def with_nothing(st, b, k):
    return step(st, b, k), None

  runs = _steps_on_meshes(init, lambda mesh: with_nothing, [task.batch(s) for s in range(3)])
  _check_against_one_device(runs, ("loss", "loss/mse", "loss/vq", "loss/act", "grad_norm"))
  state = runs["data=4,fsdp=2"][0]
  _restore_on_other_mesh(str(tmp_path / "ck"), state, "data=8", step=_save(str(tmp_path / "ck"), state))


def test_sft_meshes_match_one_device(tmp_path, samples, policy_setup):
  cfg, fast_tok, vocab, model_cfg = policy_setup
  data = sft.build_split(cfg, "train", 16, None, None, {}, fast_tok, str(tmp_path / "data"), samples)
  task = sft.make_task(cfg, data, vocab, model_cfg, {"stage": "sft"})
  rows = slice(4, 8)
  for got, want in zip(jax.tree.leaves(task.local_batch(1, rows)), jax.tree.leaves(task.batch(1))):
    np.testing.assert_array_equal(got, want[rows])
  tx = optimizer.make(cfg.optim, 3)
  init, _ = state_lib.init_train_state(task.init, tx, jax.random.key(0), _one_device())
  step = state_lib.make_train_step(task.loss, tx)

  def with_nothing(st, b, k):
    return step(st, b, k), None

  runs = _steps_on_meshes(init, lambda mesh: with_nothing, [task.batch(s) for s in range(3)],
                          meshes=POLICY_MESHES)
  _check_against_one_device(runs, ("loss", "loss/act", "acc/act", "grad_norm"))
  state = runs["data=4,fsdp=2"][0]
  _restore_on_other_mesh(str(tmp_path / "ck"), state, "data=2,fsdp=4", step=_save(str(tmp_path / "ck"), state))


def _rft_policy(model_cfg: policy_lib.PolicyConfig, vocab: vocab_lib.Vocab) -> dict:
  """Untrained weights whose output bias makes well-formed sequences common, so rewards vary in a group.

  With P(BOA) = P(EOA) = 1/4 and eight FAST ids sharing the rest at every position, about one sequence
  in sixteen is [BOA, A.., EOA]; a group of G = 4 then often mixes rewards 0 and 1 (non-zero advantages).
  """
  params = jax.device_get(policy_lib.init_jit(model_cfg, jax.random.key(0)))
  bias = np.full(vocab.size, -20.0, np.float32)
  bias[[vocab_lib.BOA, vocab_lib.EOA]] = np.log(0.25)
  used = np.nonzero(np.asarray(vocab.action_symbols) > 0)[0][:8] + vocab.action_offset
  bias[used] = np.log(0.5 / 8)
  params["head"] = {"bias": bias, "kernel": 0.1 * params["head"]["kernel"]}
  return params


def test_rft_steps_and_rollouts_match_one_device(tmp_path, samples, policy_setup):
  cfg, fast_tok, vocab, model_cfg = policy_setup
  rcfg = rft.get_config("tiny", **{"group": "4", "loop.batch_size": "8", "decay_steps": "3"})
  model = policy_lib.Policy(model_cfg)
  tables = fast_jax.tables(fast_tok)
  contexts = rft.Contexts.from_samples(samples)
  batches = [contexts.batch(sft.train_indices(len(contexts), s, 8, 0), vocab) for s in range(2)]
  params = _rft_policy(model_cfg, vocab)
  tx = optimizer.make(rcfg.optim, 3)
  init, _ = state_lib.init_train_state(lambda rng, p: (p, {"ref": p}), tx, jax.random.key(0), _one_device(),
                                       sharding.put_replicated(params, _one_device()))

  def make_step(mesh):  # the step, also returning its rollout for the comparison
    return rft.make_train_step(model, vocab, tables, rcfg.grpo, mesh, return_rollout=True)(tx, None)

  runs = _steps_on_meshes(init, make_step, batches, out_extra=True, meshes=POLICY_MESHES)
  want = runs["one"][1]
  assert min(float(m["groups/zero_advantage"]) for m, _ in want) < 1.0  # some groups carry a gradient
  assert max(float(m["grad_norm"]) for m, _ in want) > 1e-3
  _check_against_one_device(runs, ("loss", "reward/mean", "rollout/length", "grad_norm", "grpo/kl"))
  for spec in POLICY_MESHES:
    for (_, roll), (_, roll1) in zip(runs[spec][1], want):
      np.testing.assert_array_equal(roll["tokens"], roll1["tokens"], err_msg=spec)
      np.testing.assert_array_equal(roll["mask"], roll1["mask"], err_msg=spec)
      for k in ("old_logp", "ref_logp", "adv"):
        np.testing.assert_allclose(roll[k], roll1[k], rtol=RTOL, atol=RTOL, err_msg=f"{spec} {k}")
  state = runs["data=4,fsdp=2"][0]
  _restore_on_other_mesh(str(tmp_path / "ck"), state, "data=2,fsdp=4", step=_save(str(tmp_path / "ck"), state))


def test_loop_resumes_a_sharded_run_on_another_mesh(tmp_path):
  optim = config_lib.OptimConfig(peak_lr=1e-2, warmup_steps=1, decay_steps=4)
  cfg = config_lib.LoopConfig(steps=4, batch_size=16, log_every=1, ckpt_every=2, progress=False)
  task = linear_task.make_task()
  ref = loop.train(task, optim, cfg, str(tmp_path / "one"), mesh=_one_device())
  wd = str(tmp_path / "mesh")
  first = loop.train(task, optim, dataclasses.replace(cfg, steps=2), wd, mesh=sharding.make_mesh("data=4,fsdp=2"))
  second = loop.train(task, optim, cfg, wd, mesh=sharding.make_mesh("data=2,fsdp=4"))  # (4, 2)'s checkpoint
  assert first.start_step == 0 and second.start_step == 2
  np.testing.assert_allclose([r["loss"] for r in first.rows + second.rows], [r["loss"] for r in ref.rows],
                             rtol=RTOL)
  assert _tree_rel(jax.device_get(second.state.params), jax.device_get(ref.state.params)) < RTOL
  assert str(second.state.params["w"].sharding.spec) == str(jax.sharding.PartitionSpec(sharding.FSDP_AXIS))
  assert second.state.params["w"].addressable_shards[0].data.shape == (16, 64)
  with pytest.raises(ValueError, match="multiple of the data-parallel size 8"):
    loop.train(task, optim, dataclasses.replace(cfg, batch_size=12), str(tmp_path / "bad"),
               mesh=sharding.make_mesh("data=8"))


def test_cli_mesh_flag_spans_the_devices():
  args = config_lib.parse_cli(["--workdir", "/tmp/unused", "--mesh", "data=4,fsdp=2"], tok_stage.PRESETS)
  assert dict(args.mesh.shape) == {"data": 4, "fsdp": 2} and args.mesh.size == 8
  assert dict(config_lib.parse_cli(["--workdir", "/tmp/unused"], tok_stage.PRESETS).mesh.shape) == {
      "data": 8, "fsdp": 1}
  with pytest.raises(ValueError, match="expected the device count 8"):
    config_lib.parse_cli(["--workdir", "/tmp/unused", "--mesh", "data=4,fsdp=4"], tok_stage.PRESETS)
