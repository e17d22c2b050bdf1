"""KV-cache decoding: equal to full recomputation, constrained sequences always decode, groups vmap."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynvla_jax.actions import fast, fast_jax, synthetic
from dynvla_jax.models import policy as policy_lib
from dynvla_jax.policy import decoding, planner as planner_lib, vocab as vocab_lib
from tests.policy import common

B = 4


@pytest.fixture(scope="module")
def fast_tok():
  return fast.fit(synthetic.trajectories(512, seed=0), fast.get_config("tiny"))


@pytest.fixture(scope="module")
def setup(fast_tok):
  return common.random_policy(fast_tok, B)


def _jit_apply(model):
  """``model.apply`` with the parameters, compiled: run op by op, a forward pass compiles each of its
  kernels on its own, which took most of these tests' time."""
  return jax.jit(lambda params, *args, method=None: model.apply({"params": params}, *args, method=method),
                 static_argnames="method")


_sequence_logps = jax.jit(decoding.sequence_logps, static_argnums=0)  # the model is static


def test_prefix_lm_mask():
  m = np.asarray(policy_lib.prefix_lm_mask(3, 6))
  assert m[:3, :3].all() and not m[:3, 3:].any()  # the prefix never sees targets
  assert m[4].tolist() == [True] * 5 + [False]  # a target sees the prefix and itself, not later ones


@pytest.mark.parametrize("constrained", [False, True])
def test_kv_cache_equals_full_recomputation_token_for_token(setup, constrained):
  cfg = decoding.DecodeConfig(constrained=constrained)
  a = common.run(decoding.generate, setup, cfg)
  b = common.run(decoding.generate_recompute, setup, cfg)
  np.testing.assert_array_equal(np.asarray(a.tokens), np.asarray(b.tokens))
  np.testing.assert_allclose(np.asarray(a.logps), np.asarray(b.logps), atol=1e-4)
  np.testing.assert_array_equal(np.asarray(a.length), np.asarray(b.length))


def test_conv_vision_fuses_the_frames_and_decodes_as_recomputation(setup):
  vocab, cfg, _, obs, txt = setup
  conv = dataclasses.replace(cfg, vision="conv")
  assert conv.prefix_len == cfg.prefix_len - cfg.num_patches  # one token per patch location, not per frame
  params = policy_lib.init_jit(conv, jax.random.key(0))
  assert "vision_stem" in params and "frame_embedding" not in params
  model = policy_lib.Policy(conv)
  embed = jax.jit(lambda im: model.apply({"params": params}, im, txt, jnp.asarray(obs.ego_state),
                                         method=policy_lib.Policy.embed_prefix))
  n = conv.num_patches
  base = np.asarray(embed(jnp.asarray(obs.images)))
  assert base.shape == (B, conv.prefix_len, conv.hidden)
  swapped = np.asarray(embed(jnp.asarray(obs.images[:, ::-1])))
  assert np.abs(swapped[:, :n] - base[:, :n]).max() > 1e-3  # the frame order reaches every token
  np.testing.assert_allclose(swapped[:, n:], base[:, n:], atol=1e-6)  # ego and text untouched
  prev = obs.images.copy()
  prev[:, 0, :16, :16] = 255 - prev[:, 0, :16, :16]  # O_{t-1} changed in the first patch (16 px) only
  moved = np.abs(np.asarray(embed(jnp.asarray(prev)))[:, :n] - base[:, :n]).max(axis=(0, 2))
  assert moved[0] > 1e-3 and moved[n - 1] < 1e-6  # the first token sees it, the far corner does not
  fns = [jax.jit(lambda p, i, t, e, k, f=f: f(model, p, vocab, i, t, e, k, decoding.DecodeConfig()))
         for f in (decoding.generate, decoding.generate_recompute)]
  a, b = (f(params, jnp.asarray(obs.images), txt, jnp.asarray(obs.ego_state), jax.random.key(0)) for f in fns)
  np.testing.assert_array_equal(np.asarray(a.tokens), np.asarray(b.tokens))
  np.testing.assert_allclose(np.asarray(a.logps), np.asarray(b.logps), atol=1e-4)


def test_vision_config_errors(setup):
  cfg = setup[1]
  with pytest.raises(ValueError, match="PolicyConfig.vision: expected one of"):
    dataclasses.replace(cfg, vision="tubelet")
  with pytest.raises(ValueError, match="PolicyConfig.patch_size: expected a power of two"):
    policy_lib.PolicyConfig(image_size=(48, 96), patch_size=12, vision="conv")
  with pytest.raises(ValueError, match="PolicyConfig.frame_positions: expected False for vision='conv'"):
    dataclasses.replace(cfg, vision="conv", frame_positions=True)


def test_teacher_forcing_with_explicit_inputs(setup):
  """``inputs`` replaces targets[:, :-1] as what is fed: the same ids give the same logits; a changed id
  changes only the logits at and after it (causal targets); a wrong shape is a clear error."""
  vocab, cfg, params, obs, txt = setup
  apply = _jit_apply(policy_lib.Policy(cfg))
  y = jnp.asarray(np.random.default_rng(1).integers(0, vocab.size, (B, vocab.max_len)), jnp.int32)
  args = (jnp.asarray(obs.images), txt, jnp.asarray(obs.ego_state), y)
  base = apply(params, *args)
  np.testing.assert_array_equal(apply(params, *args, y[:, :-1]), base)
  changed = y[:, :-1].at[:, 5].set((y[:, 5] + 1) % vocab.size)
  out = apply(params, *args, changed)
  np.testing.assert_allclose(out[:, :6], base[:, :6], atol=1e-5)  # logit i reads inputs < i
  assert not np.allclose(out[:, 6:], base[:, 6:], atol=1e-5)
  with pytest.raises(ValueError, match="inputs of shape"):
    apply(params, *args, y)


def _one_masked_sequence(model, images, text_ids, ego_state, targets):
  """The definition of teacher forcing: prefix and targets as one sequence under the prefix-LM mask."""
  c = model.config
  x = jnp.concatenate([model.embed_prefix(images, text_ids, ego_state),
                       model.embed_targets(targets[:, :-1], jnp.arange(targets.shape[1] - 1))], axis=1)
  mask = policy_lib.prefix_lm_mask(c.prefix_len, x.shape[1])[None]
  for blk in model.blocks:
    x, _ = blk(x, mask)
  return model._logits(x[:, c.prefix_len - 1:])


def test_teacher_forcing_equals_one_masked_sequence_and_groups_share_their_prefix(setup):
  """``Policy.__call__`` runs the prefix as its own stream (once per context, the last layer only at BOS);
  its logits equal one masked sequence's, and G target rows per context equal G repeated contexts."""
  vocab, cfg, params, obs, txt = setup
  apply = _jit_apply(policy_lib.Policy(cfg))
  g = 3
  y = jnp.asarray(np.random.default_rng(2).integers(0, vocab.size, (B * g, vocab.max_len)), jnp.int32)
  ctx = (jnp.asarray(obs.images), txt, jnp.asarray(obs.ego_state))
  rep = [jnp.repeat(x, g, axis=0) for x in ctx]
  ref = apply(params, *rep, y, method=_one_masked_sequence)
  np.testing.assert_allclose(apply(params, *rep, y), ref, atol=1e-5)
  np.testing.assert_allclose(apply(params, *ctx, y), ref, atol=1e-5)
  with pytest.raises(ValueError, match="multiple of the 4 contexts"):
    apply(params, *ctx, y[:B + 1])


def _two_streams(model, images, text_ids, ego_state, targets, cut):
  prefix = model.encode_prefix(images, text_ids, ego_state)
  return model.decode_targets(prefix, targets[:, :-1]), model.decode_targets(prefix, targets[:, :cut])


def test_one_prefix_serves_target_streams_of_any_length(setup):
  """``encode_prefix`` then ``decode_targets`` (what SFT's model-fed CoT noise runs twice over one prefix)
  equals the one masked sequence; a stream of S inputs gives the first S + 1 of its logits."""
  vocab, cfg, params, obs, txt = setup
  y = jnp.asarray(np.random.default_rng(3).integers(0, vocab.size, (B, vocab.max_len)), jnp.int32)
  ctx = (jnp.asarray(obs.images), txt, jnp.asarray(obs.ego_state))
  model = policy_lib.Policy(cfg)
  ref = jax.jit(lambda p, *a: model.apply({"params": p}, *a, method=_one_masked_sequence))(params, *ctx, y)
  full, short = jax.jit(lambda p, *a: model.apply({"params": p}, *a, 5, method=_two_streams))(params, *ctx, y)
  assert full.shape == ref.shape and short.shape == (B, 6, vocab.size)
  np.testing.assert_allclose(full, ref, atol=1e-5)
  np.testing.assert_allclose(short, ref[:, :6], atol=1e-5)


def test_logps_are_the_teacher_forced_log_probs(setup):
  vocab, cfg, params, obs, txt = setup
  gen = common.run(decoding.generate, setup, decoding.DecodeConfig(temperature=1.0, constrained=True), key=3)
  tf = _sequence_logps(policy_lib.Policy(cfg), params, jnp.asarray(obs.images), txt, jnp.asarray(obs.ego_state),
                       gen.tokens)
  live = np.arange(vocab.max_len)[None] < np.asarray(gen.length)[:, None]
  np.testing.assert_allclose(np.asarray(tf)[live], np.asarray(gen.logps)[live], atol=1e-4)
  assert np.all(np.asarray(gen.logps)[~live] == 0.0)
  assert np.all(np.asarray(gen.tokens)[~live] == vocab_lib.PAD)


def test_a_given_prefix_begins_the_sequence_and_decoding_goes_on_from_it(setup):
  """Forcing the greedy sequence's own beginning gives the greedy sequence back; forcing another
  beginning (a CoT of another context) keeps it and decodes on from it, with the model's log-probs."""
  vocab, cfg, params, obs, txt = setup
  model = policy_lib.Policy(cfg)
  conf = decoding.DecodeConfig()
  gen = jax.jit(lambda prefix: decoding.generate(model, params, vocab, jnp.asarray(obs.images), txt,
                                                 jnp.asarray(obs.ego_state), jax.random.key(0), conf, prefix))
  free = common.run(decoding.generate, setup, conf)
  p = vocab.num_dyn_tokens + 2
  same = gen(free.tokens[:, :p])
  np.testing.assert_array_equal(np.asarray(same.tokens), np.asarray(free.tokens))
  rng = np.random.default_rng(1)
  truth = rng.integers(0, 64, (B, vocab.num_dyn_tokens))
  truth[:, 4:8] += 64  # the env slots hold env-codebook ids
  prefix = vocab.cot_prefix(truth)
  assert prefix.shape == (B, p) and (prefix[:, 0] == vocab_lib.BOD).all() and (prefix[:, -1] == vocab_lib.EOD).all()
  forced = gen(jnp.asarray(prefix))
  np.testing.assert_array_equal(np.asarray(forced.tokens)[:, :p], prefix)
  assert not np.array_equal(np.asarray(forced.tokens)[:, :p], np.asarray(free.tokens)[:, :p])
  tf = _sequence_logps(model, params, jnp.asarray(obs.images), txt, jnp.asarray(obs.ego_state), forced.tokens)
  live = np.arange(vocab.max_len)[None] < np.asarray(forced.length)[:, None]
  np.testing.assert_allclose(np.asarray(tf)[live], np.asarray(forced.logps)[live], atol=1e-4)
  with pytest.raises(ValueError, match="prefix expected int"):
    gen(jnp.zeros((B, vocab.max_len + 1), jnp.int32))
  with pytest.raises(ValueError, match="token_range"):
    vocab.cot_prefix(truth[:, ::-1])  # env ids in ego slots


def test_constrained_sampling_always_decodes(setup, fast_tok):
  vocab = setup[0]
  gen = common.run(decoding.generate, setup, decoding.DecodeConfig(temperature=1.5, constrained=True), key=7)
  plan = planner_lib.decode_plan(vocab, fast_jax.tables(fast_tok), gen)
  assert bool(jnp.all(plan.valid)), "a constrained sequence must parse and decode"
  free = common.run(decoding.generate, setup, decoding.DecodeConfig(temperature=1.5), key=7)
  assert not bool(jnp.all(planner_lib.decode_plan(vocab, fast_jax.tables(fast_tok), free).valid_format))


def test_top_k_one_is_greedy_and_keys_matter(setup):
  greedy = common.run(decoding.generate, setup, decoding.DecodeConfig(constrained=True))
  top1 = common.run(decoding.generate, setup, decoding.DecodeConfig(temperature=1.0, top_k=1, constrained=True))
  np.testing.assert_array_equal(np.asarray(greedy.tokens), np.asarray(top1.tokens))
  s1 = common.run(decoding.generate, setup, decoding.DecodeConfig(temperature=1.0, top_p=0.9, constrained=True), 1)
  s2 = common.run(decoding.generate, setup, decoding.DecodeConfig(temperature=1.0, top_p=0.9, constrained=True), 2)
  assert not np.array_equal(np.asarray(s1.tokens), np.asarray(s2.tokens))


def test_cot_temperature_applies_to_the_cot_segment_only(setup):
  vocab = setup[0]
  a0 = vocab.action_start
  greedy = common.run(decoding.generate, setup, decoding.DecodeConfig())
  mixed = [common.run(decoding.generate, setup, decoding.DecodeConfig(temperature=1.5, cot_temperature=0.0), key)
           for key in (1, 2)]
  for m in mixed:  # a greedy CoT segment (BOD .. BOA) under any key, whatever the action temperature
    np.testing.assert_array_equal(np.asarray(m.tokens[:, :a0]), np.asarray(greedy.tokens[:, :a0]))
  assert not np.array_equal(np.asarray(mixed[0].tokens[:, a0:]), np.asarray(mixed[1].tokens[:, a0:]))
  hot = common.run(decoding.generate, setup, decoding.DecodeConfig(temperature=1.5), 1)
  assert not np.array_equal(np.asarray(hot.tokens[:, :a0]), np.asarray(greedy.tokens[:, :a0]))
  with pytest.raises(ValueError, match="cot_temperature"):
    decoding.DecodeConfig(cot_temperature=-1.0)


def test_group_generation_equals_a_loop_over_keys(setup):
  vocab, cfg, params, obs, txt = setup
  model = policy_lib.Policy(cfg)
  conf = decoding.DecodeConfig(temperature=1.0, constrained=True)
  keys = jax.random.split(jax.random.key(5), 3)
  group = jax.jit(lambda k: decoding.generate_group(model, params, vocab, jnp.asarray(obs.images), txt,
                                                    jnp.asarray(obs.ego_state), k, conf))(keys)
  assert group.tokens.shape == (B, 3, vocab.max_len)
  one = jax.jit(lambda k: decoding.generate(model, params, vocab, jnp.asarray(obs.images), txt,
                                            jnp.asarray(obs.ego_state), k, conf))  # traced once, not per key
  for g in range(3):
    np.testing.assert_array_equal(np.asarray(group.tokens[:, g]), np.asarray(one(keys[g]).tokens))


def test_planner_checks_inputs_and_compiles_once(setup, fast_tok):
  vocab, cfg, params, obs, _ = setup
  p = planner_lib.Planner(cfg, params, vocab, fast_jax.tables(fast_tok), decoding.DecodeConfig(constrained=True))
  before = planner_lib._plan_jit._cache_size()
  out = p.plan(obs)
  assert out.trajectory.shape == (B, 8, 3) and out.valid.all()
  p.plan(planner_lib.Observation(images=obs.images[::-1].copy(), instruction=obs.instruction,
                                 ego_state=obs.ego_state))
  assert planner_lib._plan_jit._cache_size() == before + 1
  with pytest.raises(ValueError, match="images: expected uint8"):
    p.plan(planner_lib.Observation(images=obs.images[:, :1], instruction=obs.instruction,
                                   ego_state=obs.ego_state))
  with pytest.raises(ValueError, match="instruction: expected word ids"):
    p.plan(planner_lib.Observation(images=obs.images, instruction=obs.instruction + 100,
                                   ego_state=obs.ego_state))
  with pytest.raises(ValueError, match="prefix expected int ids"):
    p.plan(obs, prefix=np.zeros((B + 1, 2), np.int32))
  with pytest.raises(ValueError, match="prefix ids expected in"):
    p.plan(obs, prefix=np.full((B, 2), vocab.size, np.int32))


def test_redecode_equals_planning_and_checks_its_ids(setup, fast_tok):
  """``Planner.redecode`` of a plan's own ids gives that plan back (what the evaluation's other FAST
  decoding relies on instead of generating again)."""
  vocab, cfg, params, obs, _ = setup
  p = planner_lib.Planner(cfg, params, vocab, fast_jax.tables(fast_tok), fallback="brake")
  out = p.plan(obs)
  again = p.redecode(out.tokens, obs.ego_state)
  for f in ("trajectory", "valid", "valid_format", "fast_exact", "dynamics", "length", "tokens"):
    np.testing.assert_array_equal(getattr(again, f), getattr(out, f), err_msg=f)
  with pytest.raises(ValueError, match="redecode: expected int ids"):
    p.redecode(out.tokens[:, :3], obs.ego_state)


def test_fallback_plans():
  ego = jnp.asarray([[12.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0], [3.0, 4.0, 0.0, 0.0, 0.1]])
  brake = np.asarray(planner_lib.fallback_plan(ego, "brake"))
  x = brake[..., 0]
  assert np.all(np.diff(x, axis=1) >= 0) and np.all(brake[..., 1:] == 0)
  np.testing.assert_allclose(x[0, -1], 12.0 ** 2 / (2 * planner_lib.BRAKE_DECEL), rtol=1e-6)  # stopped by 4 s
  np.testing.assert_allclose(x[0, 0], 12.0 * 0.5 - 0.5 * planner_lib.BRAKE_DECEL * 0.25, rtol=1e-6)
  assert np.all(x[1] == 0) and x[2, -1] == pytest.approx(25.0 / (2 * planner_lib.BRAKE_DECEL))
  assert np.all(np.asarray(planner_lib.fallback_plan(ego, "stand_still")) == 0)
  with pytest.raises(ValueError, match="fallback"):
    planner_lib.fallback_plan(ego, "swerve")


def test_invalid_sequences_get_the_fallback_plan(setup, fast_tok):
  vocab, cfg, params, obs, txt = setup
  gen = decoding.Generation(tokens=jnp.full((B, vocab.max_len), vocab_lib.PAD, jnp.int32),
                            logps=jnp.zeros((B, vocab.max_len)), length=jnp.full(B, vocab.max_len))
  ego = jnp.asarray(obs.ego_state)
  plan = planner_lib.decode_plan(vocab, fast_jax.tables(fast_tok), gen, ego, "brake")
  assert not bool(jnp.any(plan.valid))
  np.testing.assert_allclose(np.asarray(plan.trajectory), np.asarray(planner_lib.fallback_plan(ego, "brake")))


def test_relaxed_fast_decodes_a_short_action_segment(setup, fast_tok):
  """A well-formed sequence whose FAST ids miss the last symbols: strict -> invalid (fallback), relaxed ->
  a plan (its missing coefficients zero) marked not exact; an exact sequence is the same either way."""
  vocab = setup[0]
  tables = fast_jax.tables(fast_tok)
  traj = synthetic.trajectories(B, seed=3)
  ids, lengths = fast_tok.encode_batch(traj)
  vocab_ids = fast_tok.bpe.get_vocab()
  one = np.asarray([[vocab_ids[c] for c in "".join(fast_tok.bpe.id_to_token(int(i)) for i in r[:n])]
                    for r, n in zip(ids, lengths)], np.int32)  # one symbol per id
  n_sym = fast_tok.config.num_symbols
  slot = np.arange(vocab.num_dyn_tokens) % vocab.tokens_per_step
  dyn = np.broadcast_to(np.asarray(vocab.dyn_low)[slot], (B, vocab.num_dyn_tokens))  # a valid code per slot
  plans = {}
  for name, n in (("full", n_sym), ("short", n_sym - 2)):
    y, _ = vocab.targets(dyn, one, np.full(B, n))
    gen = decoding.Generation(tokens=jnp.asarray(y), logps=jnp.zeros(y.shape), length=jnp.full(B, vocab.max_len))
    plans[name] = {r: jax.device_get(planner_lib.decode_plan(vocab, tables, gen, relaxed=r)) for r in (False, True)}
  for r in (False, True):
    assert plans["full"][r].valid.all() and plans["full"][r].fast_exact.all()
  np.testing.assert_array_equal(plans["full"][True].trajectory, plans["full"][False].trajectory)
  assert plans["short"][False].valid_format.all() and not plans["short"][False].valid.any()
  assert plans["short"][True].valid.all() and not plans["short"][True].fast_exact.any()
  want, _ = fast_tok.decode_batch(one, np.full(B, n_sym - 2), relaxed=True)
  np.testing.assert_allclose(plans["short"][True].trajectory, want, atol=1e-4)


def test_symbol_position_decoding_matches_teacher_forcing(setup):
  """With the FAST symbol-position embedding, the decode loop's running symbol count (from the
  constrained decoder's bookkeeping) and the teacher-forced cumulative count are the same input."""
  vocab, base, _, obs, txt = setup
  cfg = dataclasses.replace(base, symbol_position=True, fast_offset=vocab.action_offset,
                            fast_symbols=vocab.action_symbols, num_symbols=vocab.num_symbols)
  params = policy_lib.init_jit(cfg, jax.random.key(0))
  params["symbol_embedding"] = params["symbol_embedding"] * 50.0  # make the count matter at init
  model = policy_lib.Policy(cfg)
  apply = _jit_apply(model)
  args = (jnp.asarray(obs.images), txt, jnp.asarray(obs.ego_state))
  conf = decoding.DecodeConfig(temperature=1.0, constrained=True)
  gen = jax.jit(lambda p, k: decoding.generate(model, p, vocab, *args, k, conf))(params, jax.random.key(3))
  tf = _sequence_logps(model, params, *args, gen.tokens)
  live = np.arange(vocab.max_len)[None] < np.asarray(gen.length)[:, None]
  assert np.asarray(vocab.symbols_per_id())[np.asarray(gen.tokens)].sum(-1).tolist() == [vocab.num_symbols] * B
  np.testing.assert_allclose(np.asarray(tf)[live], np.asarray(gen.logps)[live], atol=1e-4)
  # The count is an input: the same tokens scored as if no symbols had been emitted differ.
  _, cache = apply(params, *args, method=policy_lib.Policy.prefill)
  tok = jnp.full((B,), vocab.action_offset, jnp.int32)
  at = lambda s: apply(params, tok, jnp.asarray(vocab.action_start), cache, s, method=policy_lib.Policy.step)[0]  # noqa: E731
  assert float(jnp.max(jnp.abs(at(jnp.zeros(B, jnp.int32)) - at(jnp.full(B, 5, jnp.int32))))) > 1e-3
  with pytest.raises(ValueError, match="symbols"):
    apply(params, tok, jnp.asarray(0), cache, method=policy_lib.Policy.step)
  with pytest.raises(ValueError, match="FAST tables"):
    policy_lib.init(dataclasses.replace(base, symbol_position=True), jax.random.key(0))
