"""ViT pieces: patchify round trip, transformer shapes, position embeddings."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynvla_jax.models import layers


def test_patchify_round_trip_and_order():
  x = jnp.arange(2 * 8 * 12 * 3, dtype=jnp.float32).reshape(2, 8, 12, 3)
  p = layers.patchify(x, 4)
  assert p.shape == (2, 6, 48)
  np.testing.assert_array_equal(p[:, 1].reshape(2, 4, 4, 3), x[:, 0:4, 4:8])  # row-major patch order
  np.testing.assert_array_equal(layers.unpatchify(p, 4, 8, 12), x)


def test_patchify_rejects_indivisible_sizes():
  with pytest.raises(ValueError, match="divisible"):
    layers.patchify(jnp.zeros((1, 10, 8, 3)), 4)
  with pytest.raises(ValueError, match="expected"):
    layers.unpatchify(jnp.zeros((1, 5, 48)), 4, 8, 12)


def test_transformer_shapes_and_position_embedding():
  m = layers.Transformer(depth=2, num_heads=2, mlp_dim=32)
  x = jax.random.normal(jax.random.key(0), (3, 7, 16))
  params = jax.jit(m.init)(jax.random.key(1), x)  # jitted: op by op each kernel compiles on its own
  y = jax.jit(m.apply)(params, x)
  assert y.shape == x.shape and bool(jnp.all(jnp.isfinite(y)))
  assert set(params["params"]) == {"block0", "block1", "ln_final"}
  pe = layers.PosEmbed(7)
  pp = pe.init(jax.random.key(2), x)
  assert pp["params"]["pos_embedding"].shape == (7, 16)
  np.testing.assert_allclose(pe.apply(pp, x) - x, jnp.broadcast_to(pp["params"]["pos_embedding"], x.shape),
                             atol=1e-6)


def test_conv_stem_tokens_are_local_patches_in_patchify_order():
  # Three stride-2 convolutions for 8-pixel patches: a [16, 32] image gives 2 x 4 tokens in row-major
  # order, each seeing only its neighbourhood (a 15-pixel receptive field).
  m = layers.ConvStem(hidden=32, patch=8)
  x = jnp.zeros((1, 16, 32, 6))
  params = jax.jit(m.init)(jax.random.key(0), x)
  assert [params["params"][f"conv{i}"]["kernel"].shape[-1] for i in range(3)] == [8, 16, 32]
  f = jax.jit(m.apply)
  y = f(params, x)
  assert y.shape == (1, 8, 32)
  bumped = f(params, x.at[:, :8, :8].set(1.0))  # the pixels of patch (0, 0)
  moved = np.abs(np.asarray(bumped - y)).max(axis=-1).reshape(2, 4)
  assert moved[0, 0] > 1e-3 and np.all(moved[:, 2:] == 0.0)
  with pytest.raises(ValueError, match="power-of-two"):
    layers.ConvStem(hidden=32, patch=6).init(jax.random.key(0), jnp.zeros((1, 12, 24, 6)))
