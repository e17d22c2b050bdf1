"""Dynamics Tokenizer: encode/decode shapes, ablation switches, token transfer, input validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynvla_jax.models import dynamics_tokenizer as dt

TINY = dict(image_size=(16, 32), bev_size=(16, 16), patch_size=8, bev_patch_size=8, hidden=32, enc_layers=1,
            dec_layers=1, num_heads=2, mlp_dim=64, action_hidden=16, m_ego=16, m_env=16, d_vq=8)


def _inputs(b=3, seed=0):
  rs = np.random.default_rng(seed)
  o_t, o_t1 = (rs.integers(0, 256, (b, 16, 32, 3), dtype=np.uint8) for _ in range(2))
  return o_t, o_t1, rs.integers(0, 6, (b, 16, 16), dtype=np.uint8)


@pytest.fixture(scope="module")
def default():
  tok = dt.Tokenizer(dt.TokenizerConfig(**TINY))
  return tok, tok.init(jax.random.key(0))


@pytest.mark.parametrize("switch", [{}, {"decouple": False}, {"image_branch": False}, {"bev_branch": False},
                                    {"n_ego": 2, "n_env": 6, "m_ego": 8, "m_env": 32}, {"dec_patch_size": 4},
                                    {"frame_fusion": "tubelet"}, {"frame_fusion": "conv"}])
def test_shapes_for_each_ablation(switch):
  # Shapes by tracing only (jax.eval_shape): no compilation, so every switch costs milliseconds.
  cfg = dt.TokenizerConfig(**{**TINY, **switch})
  tok, m = dt.Tokenizer(cfg), dt.DynamicsTokenizer(cfg)
  o_t, o_t1, bev = _inputs()
  params = jax.eval_shape(lambda: m.init(jax.random.key(0), o_t, o_t1, bev)["params"])

  def enc(p, a, b):
    return m.apply({"params": p}, a, b, method=m.encode)

  def dec(p, a, b, t):
    return m.apply({"params": p}, a, b, t, method=m.decode)

  tokens = jax.eval_shape(enc, params, o_t, o_t1)
  assert tokens.shape == (3, cfg.num_tokens) and tokens.dtype == jnp.int32
  img, logits = jax.eval_shape(dec, params, o_t, bev, tokens)
  assert (img is None) == (not cfg.image_branch) and (logits is None) == (not cfg.bev_branch)
  if img is not None:
    assert img.shape == (3, 16, 32, 3) and img.dtype == jnp.float32
  if logits is not None:
    assert logits.shape == (3, 16, 16, 6)
  out, aux = jax.eval_shape(tok.apply, params, o_t, o_t1, bev)
  assert ("action" in out) == cfg.decouple and set(aux["vq"]) == set(cfg.codebooks)
  assert aux["tokens"].shape == (3, cfg.num_tokens)
  assert ("action_fc1" in params) == cfg.decouple and ("vq_joint" in params) == (not cfg.decouple)
  assert ("img_decoder" in params) == cfg.image_branch and ("bev_decoder" in params) == cfg.bev_branch
  # The encoder sees 2S patches of one frame (sequence), S patches of both frames' channels (tubelet),
  # or S stem outputs over both whole frames (conv: 8-pixel patches, three stride-2 convolutions).
  s, pix = cfg.num_patches, 8 * 8 * 3
  fused = cfg.frame_fusion != "sequence"
  assert params["enc_pos"]["pos_embedding"].shape == ((s if fused else 2 * s), cfg.hidden)
  embed_in = {"sequence": pix, "tubelet": 2 * pix, "conv": cfg.hidden}[cfg.frame_fusion]
  assert params["enc_embed"]["kernel"].shape == (embed_in, cfg.hidden)
  assert ("enc_stem" in params) == (cfg.frame_fusion == "conv")
  if cfg.frame_fusion == "conv":
    widths = [params["enc_stem"][f"conv{i}"]["kernel"].shape for i in range(3)]
    assert widths == [(3, 3, 6, cfg.hidden // 4), (3, 3, cfg.hidden // 4, cfg.hidden // 2),
                      (3, 3, cfg.hidden // 2, cfg.hidden)]


def test_token_ranges_with_and_without_decoupling(default):
  tok, params = default
  o_t, o_t1, bev = _inputs()
  for t, cfg in ((tok, tok.config), (dt.Tokenizer(dt.TokenizerConfig(**{**TINY, "decouple": False})), None)):
    p = params if cfg is not None else t.init(jax.random.key(0))
    tokens = np.asarray(t.encode(p, o_t, o_t1))
    low, high = t.config.token_range()
    assert tokens.shape == (3, 8) and np.all((tokens >= low) & (tokens < high))
  assert tok.config.token_range()[0].tolist() == [0] * 4 + [16] * 4


def test_fsq_tokens_decode_to_the_values_the_forward_pass_used():
  cfg = dt.TokenizerConfig(**{**TINY, "quantizer": "fsq", "fsq_levels": (4, 4)})
  m = dt.DynamicsTokenizer(cfg)
  o_t, o_t1, _ = _inputs()

  def run(mdl, a, b):  # the encoder and the quantizers only (no decoder is built)
    z, tokens, _ = mdl.quantize(mdl.encode_continuous(a, b))
    return z, tokens, mdl.embed_tokens(tokens)

  params = jax.jit(lambda k: m.init(k, o_t, o_t1, method=run))(jax.random.key(0))
  z, tokens, z_again = jax.jit(lambda p: m.apply(p, o_t, o_t1, method=run))(params)
  low, high = cfg.token_range()
  assert np.all((np.asarray(tokens) >= low) & (np.asarray(tokens) < high))
  np.testing.assert_allclose(z_again, z, atol=1e-5)  # transfer (decode of given ids) sees the same z


def test_unquantized_forward_feeds_the_heads_the_continuous_dynamics(default):
  # quantize=False (the stage's quantizer-free warm-up, a traced flag): the action head reads e_t, not
  # its codes, the VQ loss is zero, and the tokens are still e_t's nearest codes.
  tok, params = default
  o_t, o_t1, bev = _inputs()
  m = tok.module

  @jax.jit
  def run(p, flag):
    e = m.apply({"params": p}, o_t, o_t1, method=m.encode_continuous)
    out, aux = tok.apply(p, o_t, o_t1, bev, flag)
    return m.apply({"params": p}, e, method=m.predict_action), out["action"], aux["vq_loss"], aux["tokens"]

  direct, action, vq_loss, tokens = run(params, jnp.asarray(False))
  np.testing.assert_allclose(action, direct, rtol=1e-5, atol=1e-5)
  assert float(vq_loss) == 0.0
  _, action_q, vq_loss_q, tokens_q = run(params, jnp.asarray(True))
  assert float(vq_loss_q) > 0.0 and not np.allclose(action_q, direct, atol=1e-4)
  np.testing.assert_array_equal(tokens, tokens_q)


def test_untrained_decoders_copy_the_current_frame(default):
  tok, params = default
  o_t, o_t1, bev = _inputs()
  img, logits = tok.decode(params, o_t, bev, tok.encode(params, o_t, o_t1))
  np.testing.assert_allclose(img, dt.image_to_float(o_t), atol=1e-6)  # zero-initialised residual head
  np.testing.assert_array_equal(np.argmax(logits, -1), bev)


def test_decode_with_tokens_of_another_scene(default):
  tok, params = default
  a_t, a_t1, _ = _inputs(seed=1)
  b_t, _, b_bev = _inputs(seed=2)
  ta, tb = np.asarray(tok.encode(params, a_t, a_t1)), np.asarray(tok.encode(params, b_t, b_t))
  e = tok.config.n_ego
  for tokens in (ta, np.concatenate([ta[:, :e], tb[:, e:]], 1), np.concatenate([tb[:, :e], ta[:, e:]], 1)):
    img, logits = tok.decode(params, b_t, b_bev, tokens)
    assert img.shape == b_t.shape and bool(jnp.all(jnp.isfinite(img))) and logits.shape[:3] == b_bev.shape


def test_float_images_in_range_are_accepted(default):
  tok, params = default
  o_t, o_t1, _ = _inputs()
  t_uint8 = tok.encode(params, o_t, o_t1)
  t_float = tok.encode(params, dt.image_to_float(o_t), dt.image_to_float(o_t1))
  np.testing.assert_array_equal(t_uint8, t_float)


@pytest.mark.parametrize("case, match", [
    ("image_shape", r"O_t: expected shape \[B, 16, 32, 3\], got \[3, 16, 30, 3\]"),
    ("image_dtype", "O_t: expected dtype uint8"),
    ("image_range", r"O_t: expected float values in \[-1, 1\], got range"),
    ("bev_shape", r"BEV_t: expected shape \[B, 16, 16\]"),
    ("bev_dtype", "BEV_t: expected an integer dtype"),
    ("bev_range", r"BEV_t: expected class ids in \[0, 6\), got range \[1, 9\]"),
    ("tokens_range", r"tokens: expected slot 4 ids in \[16, 32\), got 3"),
    ("tokens_shape", r"tokens: expected shape \[B, 8\]"),
    ("batch", "batch sizes: expected equal leading dims"),
])
def test_bad_inputs_raise_value_error(default, case, match):
  tok, params = default
  o_t, o_t1, bev = _inputs()
  tokens = np.asarray(tok.encode(params, o_t, o_t1))
  with pytest.raises(ValueError, match=match):
    if case == "image_shape":
      tok.encode(params, o_t[:, :, :30], o_t1)
    elif case == "image_dtype":
      tok.encode(params, o_t.astype(np.int32), o_t1)
    elif case == "image_range":
      tok.encode(params, o_t.astype(np.float32), o_t1)
    elif case == "bev_shape":
      tok.decode(params, o_t, bev[:, :8], tokens)
    elif case == "bev_dtype":
      tok.decode(params, o_t, bev.astype(np.float32), tokens)
    elif case == "bev_range":
      tok.decode(params, o_t, np.where(bev == 0, 9, bev).astype(np.uint8), tokens)
    elif case == "tokens_range":
      bad = tokens.copy()
      bad[0, 4] = 3  # an ego id in an env slot
      tok.decode(params, o_t, bev, bad)
    elif case == "tokens_shape":
      tok.decode(params, o_t, bev, tokens[:, :4])
    elif case == "batch":
      tok.encode(params, o_t, o_t1[:2])


@pytest.mark.parametrize("field, value", [("patch_size", 5), ("num_heads", 3), ("image_branch", None),
                                          ("dtype", "float16"), ("m_ego", 0), ("quantizer", "rvq"),
                                          ("fsq_levels", (4, 4, 2)), ("frame_fusion", "stack"),
                                          ("patch_size", 1)])
def test_invalid_configs_raise(field, value):
  kw = {**TINY, field: value}
  if field == "patch_size" and value == 1:  # divides the image, but the conv stem needs a power of two >= 2
    kw.update(frame_fusion="conv")
  if field == "image_branch":
    kw.update(image_branch=False, bev_branch=False)
  if field == "fsq_levels":  # 32 codes for TINY's codebooks of 16
    kw.update(quantizer="fsq")
  with pytest.raises(ValueError, match=f"TokenizerConfig.{field}"):
    dt.TokenizerConfig(**kw)


def test_paper_variant_matches_appendix_b():
  v = dt.VARIANTS["paper"]
  assert (v["hidden"], v["enc_layers"], v["dec_layers"]) == (1024, 12, 8)
  c = dt.TokenizerConfig()
  layout = (c.n_ego, c.n_env, c.m_ego, c.m_env, c.d_vq, c.num_tokens, c.vocab_size)
  assert layout == (4, 4, 64, 64, 32, 8, 128)
