"""Vector quantizer: straight-through gradient, nearest code, loss values, usage stats, restarts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynvla_jax.models import vq


def _apply(codebook, e, beta=0.25):
  m = vq.VectorQuantizer(num_codes=codebook.shape[0], dim=codebook.shape[1], beta=beta)
  return m.apply({"params": {"codebook": codebook}}, e)


def test_nearest_code_hand_example():
  codebook = jnp.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
  e = jnp.array([[[0.9, 0.1], [0.1, 0.2], [0.2, 0.8]]])
  _, aux = _apply(codebook, e)
  np.testing.assert_array_equal(aux["indices"], [[1, 0, 2]])


def test_nearest_code_matches_brute_force():
  k1, k2 = jax.random.split(jax.random.key(0))
  codebook = jax.random.normal(k1, (16, 8))
  e = jax.random.normal(k2, (4, 5, 8))
  brute = np.argmin(((np.asarray(e)[..., None, :] - np.asarray(codebook)) ** 2).sum(-1), axis=-1)
  np.testing.assert_array_equal(vq.nearest_code(e, codebook), brute)


def test_straight_through_gradient_is_identity():
  codebook = jax.random.normal(jax.random.key(1), (8, 4))
  e = jax.random.normal(jax.random.key(2), (1, 3, 4))
  jac = jax.jacobian(lambda x: _apply(codebook, x)[0])(e)  # [1, 3, 4, 1, 3, 4]
  np.testing.assert_allclose(jac.reshape(12, 12), np.eye(12), atol=1e-6)
  q, aux = _apply(codebook, e)
  np.testing.assert_allclose(q, codebook[aux["indices"]], atol=1e-6)  # forward value is the code


def test_loss_values_and_stop_gradients_on_a_hand_example():
  codebook = jnp.array([[0.0, 0.0], [2.0, 0.0]])
  e = jnp.array([[[0.5, 0.0]]])  # nearest code 0, squared error (0.25 + 0) / 2 = 0.125 per term
  _, aux = _apply(codebook, e)
  assert int(aux["indices"][0, 0]) == 0
  np.testing.assert_allclose(aux["codebook_loss"], 0.125)
  np.testing.assert_allclose(aux["commitment_loss"], 0.125)
  np.testing.assert_allclose(aux["loss"], 0.125 + 0.25 * 0.125)
  g_e = jax.grad(lambda x: _apply(codebook, x)[1]["loss"])(e)
  np.testing.assert_allclose(g_e, [[[0.25 * 2 * 0.5 / 2, 0.0]]])  # only the commitment term reaches e
  g_c = jax.grad(lambda c: _apply(c, e)[1]["loss"])(codebook)
  np.testing.assert_allclose(g_c, [[-2 * 0.5 / 2, 0.0], [0.0, 0.0]])  # only the codebook term reaches C


def test_usage_stats():
  stats = vq.usage_stats(jnp.array([[0, 0], [1, 3]]), num_codes=4)
  np.testing.assert_array_equal(stats["counts"], [2, 1, 0, 1])
  assert int(stats["active_codes"]) == 3
  entropy = -(0.5 * np.log(0.5) + 2 * 0.25 * np.log(0.25))
  np.testing.assert_allclose(stats["perplexity"], np.exp(entropy), rtol=1e-6)
  one = vq.stats_from_counts(jnp.array([0.0, 5.0, 0.0]))
  assert int(one["active_codes"]) == 1 and float(one["perplexity"]) == pytest.approx(1.0)


def test_usage_ema_and_dead_code_restart():
  usage = vq.update_usage_ema(jnp.full(4, 0.25), jnp.array([4.0, 0.0, 0.0, 0.0]), decay=0.5)
  np.testing.assert_allclose(usage, [0.625, 0.125, 0.125, 0.125])
  codebook = jnp.arange(8.0).reshape(4, 2)
  usage = jnp.array([0.7, 0.3, 0.0, 0.0])
  cands = jnp.full((5, 2), 100.0)
  new, new_usage, n = vq.restart_dead_codes(codebook, usage, cands, jax.random.key(0), noise_std=0.0)
  assert int(n) == 2
  np.testing.assert_array_equal(new[:2], codebook[:2])
  np.testing.assert_array_equal(new[2:], cands[:2])
  np.testing.assert_allclose(new_usage, [0.7, 0.3, 0.25, 0.25])


def test_wrong_code_width_raises():
  with pytest.raises(ValueError, match="expected"):
    _apply(jnp.zeros((4, 3)), jnp.zeros((1, 2, 5)))


def test_simvq_codes_are_frozen_basis_times_learned_map():
  """linear=True: the codes are sg(basis) @ W, W starts at identity, and only W receives the gradient."""
  basis = jnp.array([[0.0, 0.0], [2.0, 0.0]])
  m = vq.VectorQuantizer(num_codes=2, dim=2, linear=True)
  e = jnp.array([[[1.5, 0.5]]])
  params = m.init(jax.random.key(0), e)["params"]
  np.testing.assert_array_equal(params["codebook_proj"], np.eye(2))
  params = {"codebook": basis, "codebook_proj": jnp.array([[1.0, 0.0], [0.0, 3.0]])}
  w = np.asarray(params["codebook_proj"])
  q, aux = m.apply({"params": params}, e)
  np.testing.assert_allclose(m.apply({"params": params}, jnp.array([0, 1]), method=m.embed), basis @ w)
  assert int(aux["indices"][0, 0]) == 1
  np.testing.assert_allclose(q, [[[2.0, 0.0]]])
  grads = jax.grad(lambda p: m.apply({"params": p}, e)[1]["loss"])(params)
  np.testing.assert_array_equal(grads["codebook"], np.zeros((2, 2)))
  # codebook loss mean((e - q)^2) over 2 dims, q = basis[1] W = (2, 0): dL/dq = -(e - q) = (0.5, -0.5) and
  # dL/dW = basis[1]^T dL/dq = [[1, -1], [0, 0]] (only the commitment term, which W does not enter, is left)
  np.testing.assert_allclose(grads["codebook_proj"], [[1.0, -1.0], [0.0, 0.0]], atol=1e-6)


def _fsq(levels=(4, 4, 4), dim=8):
  m = vq.FiniteScalarQuantizer(levels, dim)
  params = m.init(jax.random.key(0), jnp.zeros((1, 1, dim)))
  return m, params


def test_fsq_ids_cover_the_grid_and_embed_inverts_them():
  m, params = _fsq()
  # Push each of the 3 projected scalars through its 4 levels: a grid of inputs in the projection's
  # input space, found by least squares, reaches every one of the 4^3 = 64 codes.
  kernel = np.asarray(params["params"]["down"]["kernel"])  # [8, 3]
  target = np.stack(np.meshgrid(*[np.linspace(-3, 3, 9)] * 3, indexing="ij"), -1).reshape(-1, 3)
  e = jnp.asarray(np.linalg.lstsq(kernel.T, (target - np.asarray(params["params"]["down"]["bias"])).T,
                                  rcond=None)[0].T[None], jnp.float32)
  z, aux = m.apply(params, e)
  assert aux["indices"].min() >= 0 and aux["indices"].max() < 64
  assert int(aux["active_codes"]) == 64  # no code is unreachable
  np.testing.assert_allclose(m.apply(params, aux["indices"], method=m.embed), z, atol=1e-5)
  assert float(aux["loss"]) == 0.0


def test_fsq_straight_through_gradient_reaches_the_encoder():
  m, params = _fsq()
  e = jax.random.normal(jax.random.key(3), (2, 4, 8))
  g = jax.grad(lambda x: jnp.sum(m.apply(params, x)[0] ** 2))(e)
  assert float(jnp.abs(g).sum()) > 0.0  # rounding is differentiated as the identity
