"""Stage 2 end to end on the tiny world: data, SFT for both CoT modes, resume, evaluation, hand-off errors."""

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynvla_jax.actions import fast
from dynvla_jax.models import dynamics_tokenizer as dt
from dynvla_jax.models import layers
from dynvla_jax.models import policy as policy_lib
from dynvla_jax.policy import decoding
from dynvla_jax.policy import vocab as vocab_lib
from dynvla_jax.stages import evaluate
from dynvla_jax.stages import sft
from dynvla_jax.stages import tokenizer as tok_stage
from dynvla_jax.train import loop
from dynvla_jax.train import metrics

TOK = {"hidden": "32", "mlp_dim": "64", "action_hidden": "16", "data.source": "synthetic", "train_pool": "8",
       "val_size": "2", "eval.batch_size": "8", "figure_examples": "2", "log_every": "1", "ckpt_every": "2",
       "progress": "false", "loop.steps": "2"}
SFT = {"num_train": "32", "num_test": "8", "log_every": "2", "ckpt_every": "2", "progress": "false",
       "eval.batch_size": "8", "latency_samples": "0", "decay_steps": "8"}


@pytest.fixture(scope="module")
def tok_dir(tmp_path_factory):
  wd = str(tmp_path_factory.mktemp("tok"))
  cfg = tok_stage.get_config("tiny", **TOK)
  loop.prepare_workdir(wd, cfg)
  loop.train(tok_stage.make_task(cfg, tok_stage.synthetic_clips(cfg.world_config(), 8, 0)), cfg.optim,
             cfg.loop, wd)
  return wd


@pytest.fixture(scope="module")
def ds(tiny_world):
  return tiny_world


def _cfg(steps, **kw):
  return sft.get_config("tiny", **{**SFT, "loop.steps": str(steps), **kw})


# The CoT input noise fed from the model's own teacher-forced CoT: it runs in the jitted train step.
NOISE = {"loss.cot_input_noise": "0.3", "loss.cot_input_source": "model"}


def test_dynamics_cot_trains_evaluates_and_resumes(tmp_path, tok_dir, ds):
  wd = str(tmp_path / "sft")
  s1 = sft.main(_cfg(2, tokenizer_dir=tok_dir, horizon="1", **NOISE), wd, ds=ds)
  assert s1["training"]["resumed_from"] == 0 and s1["training"]["num_traces"] == 1
  summary = json.load(open(os.path.join(wd, "summary.json")))
  assert summary["cot"] == "dynamics" and summary["horizon"] == 1 and summary["count"] == 8
  assert json.load(open(os.path.join(wd, "config.json")))["loss"]["cot_input_source"] == "model"
  for k in ("nc", "dac", "ttc", "comfort", "ep", "pdms", "ade"):
    assert np.isfinite(summary["overall"][k]), k
  assert 0.0 <= summary["validity"] <= summary["format_validity"] <= 1.0
  assert 0.0 <= summary["fast_exact"] <= summary["format_validity"] and summary["relaxed_fast"] is False
  # Also scored with the other FAST decoding: relaxed rescues the well-formed rows of a wrong symbol count.
  assert summary["relaxed"]["validity"] >= summary["validity"]
  assert set(summary["dynamics_accuracy"]) >= {"all", "ego_slots", "env_slots"}
  assert 0.0 < summary["constant_velocity"]["pdms"] <= 1.0
  assert os.path.exists(os.path.join(wd, "fast", "fast_tokenizer.json"))
  assert any(f.startswith("sft_train_32_") for f in os.listdir(os.path.join(wd, "data")))
  s2 = sft.main(_cfg(4, tokenizer_dir=tok_dir, horizon="1", **NOISE), wd, ds=ds)  # more steps: resume
  assert s2["training"]["resumed_from"] == 2
  rows = metrics.read(os.path.join(wd, metrics.METRICS_FILE))
  assert [r["step"] for r in rows] == [2, 4] and all(np.isfinite(r["loss/dyn"]) for r in rows)
  planner, assets = sft.load(wd)
  assert assets["stage"] == "sft" and planner.vocab.horizon == 1 and planner.vocab.max_len == 1 + 8 + 2 + 25
  # The CoT oracle: its "own" row is the ordinary greedy evaluation; "true" plans from the true tokens.
  cfg = _cfg(4, tokenizer_dir=tok_dir, horizon="1", **NOISE)
  ctx = sft.prepare(cfg, wd, ds=ds)
  oracle = sft.cot_oracle(planner, ctx["test_samples"], ctx["test"], batch_size=8)
  s2_again = sft.evaluate(planner, ctx["test_samples"], ctx["test"], cfg.eval, other=False)
  assert oracle["own"]["overall"] == s2_again["overall"]
  assert oracle["own"]["cot_accuracy"] == pytest.approx(s2_again["dynamics_accuracy"]["all"] * s2_again["format_validity"])
  assert oracle["true"]["cot_accuracy"] == oracle["true"]["format_validity"]  # every well-formed CoT is the truth
  # Constrained, every sequence is well formed: the forced CoT is the truth everywhere, another scene's is not.
  constrained = dataclasses.replace(planner, decode=decoding.DecodeConfig(constrained=True))
  oracle = sft.cot_oracle(constrained, ctx["test_samples"], ctx["test"], batch_size=8)
  assert oracle["true"]["cot_accuracy"] == 1.0 and oracle["true"]["validity"] == 1.0
  assert oracle["other_scene"]["cot_accuracy"] < 1.0
  # The evaluation's CoT oracle of the finished run (its own data path): "own" is the stage's evaluation.
  row = evaluate.cot_oracle(wd)
  assert row["method"] == "sft_dynamics_k1" and row["own"]["overall"] == s2["overall"]
  assert f"| {row['name']} |" in evaluate.cot_oracle_table([row])
  assert set(oracle["true"]["pdms_per_family"]) <= set(s2_again["per_family"])
  with pytest.raises(ValueError, match="different config"):  # a changed horizon is not a resume
    sft.main(_cfg(6, tokenizer_dir=tok_dir, horizon="2", **NOISE), wd, ds=ds)


def test_without_cot_needs_no_tokenizer(tmp_path, ds):
  """Also, end to end: the `small` preset's FAST without BPE (one action id per DCT symbol: the vocabulary
  reserves only the alphabet, and the fitted tokenizer saved in the workdir is what the policy loads), the
  ordinal soft action targets (which need it), the FAST symbol-position option (the vocabulary's tables
  reach the saved policy), the expected readout and the forward quantile (which need it too, and are
  scored beside the chosen ids and the argmax speed). The dynamics test and the RFT tests' SFT run keep BPE."""
  wd = str(tmp_path / "none")
  opts = {"model.symbol_position": "true", "fast.bpe": "false", "loss.act_smoothing": "1.0",
          "loss.aux_bev": "2.0", "loss.aux_bev_grid": "8", "loss.aux_bev_frames": "2",
          "eval.expected_channels": "1,2", "eval.forward_quantile": "0.1"}
  s = sft.main(_cfg(2, cot="none", **opts), wd, ds=ds)
  assert s["cot"] == "none" and s["horizon"] == 0 and "dynamics_accuracy" not in s
  assert list(s["decoding"]["expected_channels"]) == [1, 2] and s["decoding"]["forward_quantile"] == 0.1
  # The argmax speed id, decoded again beside the quantile's.
  assert set(s["argmax_forward"]["per_family"]) == set(s["per_family"]) and 0 <= s["argmax_forward"]["validity"] <= 1
  assert np.isfinite(s["argmax_readout"]["overall"]["pdms"])  # the same sequences from the chosen ids
  assert set(s["argmax_readout"]["per_family"]) == set(s["per_family"])
  with pytest.raises(ValueError, match="expected a Dynamics-CoT policy"):
    sft.cot_oracle(sft.load(wd)[0], None, None)
  assert 0.0 <= s["validity"] <= 1.0 and np.isfinite(s["overall"]["pdms"])
  assert json.load(open(os.path.join(wd, "config.json")))["loss"]["act_smoothing"] == 1.0
  planner, _ = sft.load(wd)
  assert planner.vocab.action_start == 1 and planner.vocab.num_dyn_tokens == 0
  tok = fast.load(os.path.join(wd, "fast"))
  assert tok.config.bpe is False and planner.vocab.num_actions == tok.alphabet_size
  assert set(planner.vocab.action_symbols) == {1}
  c, v = planner.config, planner.vocab
  assert c.symbol_position and c.fast_offset == v.action_offset and c.fast_symbols == v.action_symbols
  assert c.num_symbols == v.num_symbols and "symbol_embedding" in planner.params
  rows = metrics.read(os.path.join(wd, metrics.METRICS_FILE))
  assert "loss/dyn" in rows[0] and rows[0]["loss/dyn"] == 0.0  # no dynamics segment to learn
  # The auxiliary BEV term is logged, and the saved policy keeps its head (never decoded).
  assert all(np.isfinite(r["loss/aux"]) for r in rows)
  assert c.aux_outputs == 2 * 64 and "aux_head" in planner.params
  # Without a CoT the CoT input noise and lambda_act change nothing, so the finished run is reused.
  again = sft.main(_cfg(2, cot="none", **opts, **{"loss.cot_input_noise": "0.5", "loss.act": "3.0"}), wd, ds=ds)
  assert again["training"]["resumed_from"] == 2 and again["overall"] == s["overall"]


def _vocab(symbols=(1,) * 6):
  return vocab_lib.Vocab(num_words=3, dyn_low=(0,), dyn_high=(4,), num_dynamics=4, num_actions=len(symbols),
                         action_symbols=tuple(symbols), num_symbols=24)


def test_ordinal_targets_spread_only_over_action_ids():
  v = _vocab()
  t = sft.ordinal_targets(v, 1.0)
  lo = v.action_offset
  np.testing.assert_allclose(t.sum(axis=1), 1.0, rtol=1e-6)
  np.testing.assert_array_equal(t[:lo], np.eye(v.size, dtype=np.float32)[:lo])  # specials, words, dynamics
  assert np.all(t[lo:, :lo] == 0)  # an action target never leaks onto EOA or a dynamics id
  row = t[lo + 2, lo:]
  assert np.argmax(row) == 2 and row[1] == pytest.approx(row[3]) and row[1] > row[0] > row[5] > 0
  np.testing.assert_array_equal(sft.ordinal_targets(v, 0.0), np.eye(v.size, dtype=np.float32))
  with pytest.raises(ValueError, match="without BPE"):  # BPE ids are not ordinal
    sft.ordinal_targets(_vocab((1, 1, 2, 1, 3, 1)), 1.0)


def test_segment_losses_with_soft_targets():
  v = _vocab()
  logits = jax.random.normal(jax.random.key(0), (2, 5, v.size))
  targets = jnp.asarray([[v.action_offset, v.action_offset + 3, vocab_lib.EOA, 0, 0]] * 2)
  segments = jnp.asarray([[2, 2, 2, 0, 0]] * 2, jnp.int8)
  soft = sft.ordinal_targets(v, 0.7)
  m = sft.segment_losses(logits, targets, segments, jnp.asarray(soft))
  logp = np.asarray(jax.nn.log_softmax(logits, axis=-1))
  want = -np.mean([np.sum(soft[t] * logp[b, i]) for b in range(2) for i, t in enumerate(targets[b, :3])])
  assert float(m["loss/act"]) == pytest.approx(want, rel=1e-5)
  hard = sft.segment_losses(logits, targets, segments)
  np.testing.assert_allclose(sft.segment_losses(logits, targets, segments, jnp.eye(v.size))["loss/act"],
                             hard["loss/act"], rtol=1e-6)
  assert float(m["acc/act"]) == float(hard["acc/act"])  # accuracy stays the argmax's


def test_cot_input_noise_replaces_only_cot_tokens_within_their_slot():
  v = vocab_lib.Vocab(num_words=3, dyn_low=(0, 0, 4, 4), dyn_high=(4, 4, 8, 8), num_dynamics=8, num_actions=6,
                      action_symbols=(1,) * 6, num_symbols=24, horizon=2)
  dyn = np.tile(np.array([[1, 2, 5, 6, 3, 0, 7, 4]], np.int32), (64, 1))
  acts = np.tile(np.arange(24, dtype=np.int32) % 6, (64, 1))
  y, seg = v.targets(dyn, acts, np.full(64, 24))
  low, high = v.slot_windows()
  y, seg = jnp.asarray(y), jnp.asarray(seg)
  same = sft.corrupt_cot_inputs(y, seg, low, high, 0.0, jax.random.key(0))
  np.testing.assert_array_equal(same, y[:, :-1])
  noisy = np.asarray(sft.corrupt_cot_inputs(y, seg, low, high, 1.0, jax.random.key(0)))
  cot = np.asarray(seg[:, :-1]) == 1
  np.testing.assert_array_equal(noisy[~cot], np.asarray(y)[:, :-1][~cot])  # actions, BOA, padding kept
  pos = np.broadcast_to(np.arange(noisy.shape[1]), noisy.shape)
  assert np.all((noisy[cot] >= low[pos[cot]]) & (noisy[cot] < high[pos[cot]]))  # ego ids stay ego ids
  assert np.mean(noisy[cot] != np.asarray(y)[:, :-1][cot]) > 0.5  # BOD / EOD windows hold one id each
  half = np.asarray(sft.corrupt_cot_inputs(y, seg, low, high, 0.5, jax.random.key(1)))
  changed = np.mean(half[cot] != np.asarray(y)[:, :-1][cot])
  assert 0.2 < changed < 0.5, changed
  np.testing.assert_array_equal(half, sft.corrupt_cot_inputs(y, seg, low, high, 0.5, jax.random.key(1)))
  # From the model: each picked CoT token becomes the most likely id *of its slot*, even where an id of
  # another slot (or an action id) scores higher.
  logits = np.array(jax.random.normal(jax.random.key(2), y.shape + (v.size,)))
  logits[..., -1] = 100.0  # the last id (an action id) is the most likely everywhere
  fed = np.asarray(sft.corrupt_cot_inputs(y, seg, low, high, 1.0, jax.random.key(0), jnp.asarray(logits)))
  np.testing.assert_array_equal(fed[~cot], np.asarray(y)[:, :-1][~cot])
  ids = np.arange(v.size)
  for b, j in zip(*np.nonzero(cot)):
    inside = (ids >= low[j]) & (ids < high[j])
    assert fed[b, j] == ids[inside][np.argmax(logits[b, j][inside])]


def test_cot_input_source_is_checked_and_inert_without_a_cot():
  with pytest.raises(ValueError, match=r"cot_input_source: expected one of \('uniform', 'model'\)"):
    _cfg(2, **{"loss.cot_input_source": "oracle"})
  assert "loss.cot_input_source" in sft.inert_keys(_cfg(2, cot="none"))
  assert not {"loss.cot_input_noise", "loss.cot_input_source"} & set(sft.inert_keys(_cfg(2, cot="dynamics", horizon="2")))
  # The auxiliary BEV target's grid and frames are inert without its loss, and only then.
  assert "loss.aux_bev_grid" in sft.inert_keys(_cfg(2, cot="dynamics", horizon="2"))
  assert not sft.inert_keys(_cfg(2, cot="dynamics", horizon="2", **{"loss.aux_bev": "1.0"}))


def test_lambda_act_weighs_the_actions_against_the_cot_and_is_inert_without_one(tmp_path, tok_dir, ds):
  """L_SFT = L_dyn + lambda_act L_act with a CoT; without one the loss is L_act whatever lambda_act."""
  for cot, extra in (("dynamics", {"tokenizer_dir": tok_dir, "horizon": "1"}), ("none", {})):
    losses, base = {}, _cfg(2, cot=cot, **extra)
    ctx = sft.prepare(base, str(tmp_path / cot), with_test=False, ds=ds)  # lambda_act does not touch the data
    for act in (1.0, 3.0):
      cfg = dataclasses.replace(base, loss=dataclasses.replace(base.loss, act=act))
      task = sft.make_task(cfg, ctx["train"], ctx["vocab"], ctx["model"], ctx["assets"])
      params, state = jax.jit(task.init)(jax.random.key(0))
      loss, out = jax.jit(lambda p, b: task.loss(p, state, b, jax.random.key(1)))(params, task.batch(0))
      losses[act] = (float(loss), {k: float(v) for k, v in out["metrics"].items()})
    for act, (loss, m) in losses.items():
      want = m["loss/dyn"] + act * m["loss/act"] if cot == "dynamics" else m["loss/act"]
      assert m["loss/act"] > 0 and loss == pytest.approx(want, rel=1e-6), (cot, act)
    assert (losses[3.0][0] > losses[1.0][0] + 1e-3) == (cot == "dynamics")
  assert "loss.act" in sft.inert_keys(_cfg(2, cot="none"))
  assert "loss.act" not in sft.inert_keys(_cfg(2, cot="dynamics", horizon="2"))
  # The small preset weighs the actions 3 to 1 (measured; README), the paper's presets keep 1.
  assert sft.get_config("small").loss.act == 3.0 and sft.get_config("paper").loss.act == 1.0


def test_act_smoothing_config_errors():
  with pytest.raises(ValueError, match="act_smoothing"):
    _cfg(2, **{"loss.act_smoothing": "-1"})
  with pytest.raises(ValueError, match="fast.bpe=False"):
    _cfg(2, **{"loss.act_smoothing": "1.0", "fast.bpe": "true"})
  with pytest.raises(ValueError, match="cot_input_noise"):
    _cfg(2, **{"loss.cot_input_noise": "1.5"})
  # The readouts' errors come with the config, before any training.
  with pytest.raises(ValueError, match=r"forward_quantile: expected a float in \[0, 1\)"):
    _cfg(2, **{"fast.bpe": "false", "eval.forward_quantile": "1.5"})
  with pytest.raises(ValueError, match="risk_quantile: expected a float in"):
    _cfg(2, **{"fast.bpe": "false", "eval.risk_quantile": "0.1", "eval.temperature": "1.0"})
  with pytest.raises(ValueError, match="risk_quantile read the distribution over FAST ids.*fast.bpe=False"):
    _cfg(2, **{"eval.risk_quantile": "0.1", "fast.bpe": "true"})


def test_sft_loss_falls_on_a_fixed_dataset(tmp_path, ds):
  wd = str(tmp_path / "fit")
  cfg = _cfg(40, cot="none", num_train="16", log_every="10", ckpt_every="40", peak_lr="3e-3", decay_steps="0")
  loop.prepare_workdir(wd, cfg)
  ctx = sft.prepare(cfg, wd, with_test=False, ds=ds)
  res = loop.train(sft.make_task(cfg, ctx["train"], ctx["vocab"], ctx["model"], ctx["assets"]), cfg.optim,
                   cfg.loop, wd)
  first, last = res.rows[0]["loss"], res.rows[-1]["loss"]
  assert last < 0.5 * first, (first, last)
  assert res.rows[-1]["acc/act"] > res.rows[0]["acc/act"]


def test_tokenizer_hand_off_errors(tmp_path, tok_dir):
  with pytest.raises(ValueError, match="needs a trained tokenizer"):
    sft.load_tokenizer(_cfg(2))
  with pytest.raises(ValueError, match="no finished tokenizer checkpoint"):
    sft.load_tokenizer(_cfg(2, tokenizer_dir=str(tmp_path / "missing")))
  with pytest.raises(ValueError, match="expected an SFT"):
    sft.load(tok_dir)
  _, _, ident = sft.load_tokenizer(_cfg(2, tokenizer_dir=tok_dir))
  other = {"tokenizer_config": {**ident["tokenizer_config"], "m_ego": 32}}
  with pytest.raises(ValueError, match="m_ego"):
    sft.check_tokenizer_compatible(ident, other)
  with pytest.raises(ValueError, match="horizon"):
    _cfg(2, horizon="9")
  with pytest.raises(ValueError, match="cot"):
    _cfg(2, cot="text")


def test_encoder_init_starts_the_policy_from_the_stage1_encoder(tmp_path, tok_dir, ds):
  # The policy sized as the tokenizer fixture's encoder (width 32, 2 heads, MLP 64, patch 8).
  enc_model = {"model.hidden": "32", "model.mlp_dim": "64", "model.num_heads": "2"}
  cfg = _cfg(2, cot="none", tokenizer_dir=tok_dir, encoder_init="true", **enc_model)
  ctx = sft.prepare(cfg, str(tmp_path / "enc"), with_test=False, ds=ds)
  assert ctx["model"].frame_positions
  task = sft.make_task(cfg, ctx["train"], ctx["vocab"], ctx["model"], ctx["assets"], ctx["encoder"])
  params, _ = jax.jit(task.init)(jax.random.key(0), task.init_batch())  # one program, not op by op
  _, tok_params = tok_stage.load(tok_dir)
  # The image tokens the policy starts from are the encoder's: E_dyn(O_{t-1}, O_t)'s input sequence.
  batch = task.batch(0)
  model = policy_lib.Policy(ctx["model"])
  prefix = jax.jit(lambda p: model.apply({"params": p}, batch.images, batch.text, batch.ego_state,
                                         method="embed_prefix"))(params)
  frames = [layers.patchify(dt.image_to_float(jnp.asarray(batch.images[:, f])), 8) for f in (0, 1)]
  x = jnp.concatenate(frames, axis=1) @ tok_params["enc_embed"]["kernel"] + tok_params["enc_embed"]["bias"]
  x = x + tok_params["enc_pos"]["pos_embedding"][None]
  np.testing.assert_allclose(prefix[:, :x.shape[1]], x, rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(params["block0"]["mlp"]["fc1"]["kernel"],
                                tok_params["encoder"]["block0"]["mlp"]["fc1"]["kernel"])
  fresh = policy_lib.init_jit(ctx["model"], jax.random.key(0))  # later blocks and the rest stay as initialised
  np.testing.assert_array_equal(params["block1"]["attn"]["qkv"]["kernel"], fresh["block1"]["attn"]["qkv"]["kernel"])
  np.testing.assert_array_equal(params["head"]["kernel"], fresh["head"]["kernel"])


def test_encoder_init_errors(tmp_path, tok_dir, ds):
  with pytest.raises(ValueError, match="encoder_init.*--tokenizer"):
    sft.prepare(_cfg(2, cot="none", encoder_init="true"), str(tmp_path / "a"), with_test=False, ds=ds)
  # The tiny policy is 64 wide with 2 heads and MLP 128; the fixture's encoder is 32 wide with MLP 64.
  with pytest.raises(ValueError, match=r"does not fit the policy.*'hidden': \(64, 32\).*'mlp_dim': \(128, 64\)"):
    sft.prepare(_cfg(2, cot="none", tokenizer_dir=tok_dir, encoder_init="true"), str(tmp_path / "b"),
                with_test=False, ds=ds)
  with pytest.raises(ValueError, match="encoder_init: expected model.vision='patches'.*got 'conv'"):
    sft.prepare(_cfg(2, cot="none", tokenizer_dir=tok_dir, encoder_init="true", **{"model.vision": "conv"}),
                str(tmp_path / "c"), with_test=False, ds=ds)


def test_bev_occupancy_marks_the_cells_that_hold_an_object():
  bev = np.zeros((1, 3, 8, 8), np.uint8)  # non_drivable everywhere
  bev[0, :, :, 2:6] = 1  # a drivable band: never an object
  bev[0, 0, 5, 2] = 3  # a vehicle pixel in frame 0, cell (2, 1) of a 4 x 4 grid
  bev[0, 1, 0, 7] = 4  # a pedestrian pixel in frame 1, cell (0, 3)
  bev[0, 1, 7, 7] = 2  # a lane marking: not an object
  out = sft.bev_occupancy(bev, grid=4, frames=2)  # frame 2 left out
  assert out.shape == (1, 2 * 16) and out.dtype == np.uint8
  assert np.flatnonzero(out[0]).tolist() == [2 * 4 + 1, 16 + 3]


def test_aux_bev_head_trains_on_the_frames_and_leaves_the_token_logits_alone(tmp_path, ds):
  wd = str(tmp_path / "aux")
  cfg = _cfg(2, cot="none", **{"loss.aux_bev": "2.0", "loss.aux_bev_grid": "8", "loss.aux_bev_frames": "2"})
  ctx = sft.prepare(cfg, wd, with_test=False, ds=ds)
  samples = sft.load_samples(ds, "train", 32)
  np.testing.assert_array_equal(ctx["train"].aux, sft.bev_occupancy(np.asarray(samples.bev), 8, 2))
  assert ctx["model"].aux_outputs == 2 * 64 and ctx["train"].aux.any()
  task = sft.make_task(cfg, ctx["train"], ctx["vocab"], ctx["model"], ctx["assets"])
  params, extra = jax.jit(task.init)(jax.random.key(0))
  batch = task.batch(0)
  model = policy_lib.Policy(ctx["model"])
  args = (batch.images, batch.text, batch.ego_state, batch.targets)
  logits, aux_logits = jax.jit(lambda p: model.apply({"params": p}, *args, with_aux=True))(params)
  np.testing.assert_array_equal(logits, jax.jit(lambda p: model.apply({"params": p}, *args))(params))
  assert aux_logits.shape == (8, 2 * 64)
  # The weighted sigmoid cross-entropy is part of the loss, and its gradient reaches the patch embedding.
  metrics_of = jax.jit(lambda p: task.loss(p, extra, batch, jax.random.key(1)))
  loss, out = metrics_of(params)
  m = out["metrics"]
  np.testing.assert_allclose(loss, m["loss/act"] + 2.0 * m["loss/aux"], rtol=1e-6)
  g = jax.jit(jax.grad(lambda p: task.loss(p, extra, batch, jax.random.key(1))[1]["metrics"]["loss/aux"]))(params)
  assert float(jnp.abs(g["patch_embed"]["kernel"]).max()) > 0 and float(jnp.abs(g["head"]["kernel"]).max()) == 0


def test_aux_bev_config_errors():
  with pytest.raises(ValueError, match="aux_bev: expected a weight >= 0"):
    _cfg(2, **{"loss.aux_bev": "-1"})
  with pytest.raises(ValueError, match=r"aux_bev_grid a divisor of the BEV size \(32, 32\)"):
    _cfg(2, **{"loss.aux_bev": "1", "loss.aux_bev_grid": "5"})
  with pytest.raises(ValueError, match=r"aux_bev_frames <= 5 BEV frames"):
    _cfg(2, **{"loss.aux_bev": "1", "loss.aux_bev_frames": "6"})
  with pytest.raises(ValueError, match="aux_bev > 0 is not supported with cot_input_source='model'"):
    _cfg(2, cot="dynamics", horizon="1", **NOISE, **{"loss.aux_bev": "1"})
  _cfg(2, cot="none", **NOISE, **{"loss.aux_bev": "1"})  # without a CoT the noise (and its source) is inert
  with pytest.raises(ValueError, match="with_aux=True needs a policy with aux_outputs"):
    cfg = policy_lib.PolicyConfig(image_size=(32, 64), patch_size=8, hidden=32, depth=1, num_heads=2,
                                  mlp_dim=64, vocab_size=64, max_len=8)
    jax.eval_shape(lambda: policy_lib.Policy(cfg).init(jax.random.key(0), *policy_lib.dummy_inputs(cfg),
                                                       with_aux=True))
