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
