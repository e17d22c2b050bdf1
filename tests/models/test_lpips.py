"""LPIPS (Zhang et al. 2018) in Flax: shapes, metric properties, weights file, PyTorch key conversion.

Narrow random trunks on tiny images keep these fast; the check against the reference ``lpips`` package
(full VGG16, torch) is ``make verify`` (tests_verify/).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynvla_jax.models import lpips

BLOCKS = ((4, 4), (8, 8), (8, 8, 8), (8, 8, 8), (8, 8, 8))  # VGG16's layout, narrow


def _params(seed=0, blocks=BLOCKS):
  rs = np.random.default_rng(seed)
  flat = {}
  for k, shape in lpips.param_shapes(blocks).items():
    if k.endswith("/kernel"):
      flat[k] = rs.normal(0, np.sqrt(2.0 / (9 * shape[2])), shape).astype(np.float32)
    elif k.endswith("/bias"):
      flat[k] = rs.normal(0, 0.01, shape).astype(np.float32)
    else:
      flat[k] = rs.uniform(0, 1, shape).astype(np.float32)
  return lpips.unflatten(flat)


def _images(b=3, h=16, w=24, seed=0):
  rs = np.random.default_rng(seed)
  return rs.uniform(0, 1, (b, h, w, 3)).astype(np.float32)


@pytest.fixture(scope="module")
def params():
  return _params()


def test_shapes_and_the_full_vgg16_tree():
  x = jnp.zeros((2, 32, 48, 3))
  feats = jax.eval_shape(lambda p: lpips.VGG16Features(BLOCKS).apply({"params": p["vgg"]}, x), _params())
  assert [f.shape for f in feats] == [(2, 32, 48, 4), (2, 16, 24, 8), (2, 8, 12, 8), (2, 4, 6, 8), (2, 2, 3, 8)]
  # The default module's parameter tree is the one the weights file holds (13 convs of VGG16).
  tree = jax.eval_shape(lambda: lpips.VGG16Features().init(jax.random.key(0), x)["params"])
  shapes = {f"vgg/{n}/{k}": tuple(v.shape) for n, c in tree.items() for k, v in c.items()}
  assert shapes == {k: v for k, v in lpips.param_shapes().items() if k.startswith("vgg/")}
  assert lpips.blocks_of(lpips.unflatten({k: np.zeros(s, np.float32) for k, s in lpips.param_shapes().items()})
                         ) == lpips.VGG16_BLOCKS
  d = jax.eval_shape(lpips.lpips_per_layer, _params(), x, x)
  assert d.shape == (2, 5) and jax.eval_shape(lpips.lpips, _params(), x, x).shape == (2,)


def test_identity_symmetry_positivity(params):
  x, y = _images(seed=0), _images(seed=1)
  f = jax.jit(lpips.lpips)
  # Exactly 0 op by op; under jit XLA may fuse the two trunk passes differently (~1e-15 apart).
  np.testing.assert_array_equal(np.asarray(lpips.lpips(params, x, x)), 0.0)
  assert np.all(np.abs(np.asarray(f(params, x, x))) < 1e-12)
  dxy, dyx = np.asarray(f(params, x, y)), np.asarray(f(params, y, x))
  np.testing.assert_allclose(dxy, dyx, rtol=1e-6)
  assert np.all(dxy > 0)
  # Closer images are closer: a small perturbation scores below an unrelated image.
  near = np.clip(x + 0.01 * np.random.default_rng(2).normal(size=x.shape), 0, 1).astype(np.float32)
  assert np.all(np.asarray(f(params, x, near)) < dxy)


def test_gradient_is_finite_at_equal_and_black_images(params):
  x = _images(b=2)
  black = np.zeros_like(x)
  g = jax.jit(jax.grad(lambda a, p, b: jnp.sum(lpips.lpips(p, a, b))))
  for a, b in ((x, x), (black, black), (black, x), (x, black)):
    assert np.all(np.isfinite(np.asarray(g(a, params, b))))
  assert np.max(np.abs(np.asarray(g(x, params, x)))) < 1e-7 * np.max(np.abs(np.asarray(g(x, params, black))))


def test_bad_inputs_raise(params):
  with pytest.raises(ValueError, match="H, W >= 16"):
    lpips.lpips(params, _images(h=8), _images(h=8))
  with pytest.raises(ValueError, match="one shape"):
    lpips.lpips(params, _images(h=16), _images(h=24))


def test_weights_file_roundtrip_and_malformed_files(tmp_path, params):
  path = str(tmp_path / "w.npz")
  lpips.save(path, params, BLOCKS)
  back = lpips.load(path, BLOCKS)
  x, y = _images(seed=3), _images(seed=4)
  np.testing.assert_array_equal(np.asarray(lpips.lpips(back, x, y)), np.asarray(lpips.lpips(params, x, y)))

  with pytest.raises(FileNotFoundError, match="convert_lpips"):
    lpips.load(str(tmp_path / "missing.npz"))
  with pytest.raises(ValueError, match="no weights file given.*convert_lpips"):
    lpips.load("")
  (tmp_path / "junk.npz").write_bytes(b"not a zip file")
  with pytest.raises(ValueError, match="junk.npz: expected an LPIPS weights .npz"):
    lpips.load(str(tmp_path / "junk.npz"))
  with pytest.raises(ValueError, match="conv1_1/kernel"):  # VGG16 widths expected, narrow ones given
    lpips.load(path)

  flat = {k: np.asarray(v) for k, v in lpips._flatten(params).items()}
  cases = {
      "format": ({**flat}, "expected format"),
      "missing": ({**{k: v for k, v in flat.items() if k != "lin/relu3_3"}, "format": lpips.FORMAT},
                  r"missing \['lin/relu3_3'\]"),
      "shape": ({**flat, "vgg/conv2_1/bias": np.zeros(3, np.float32), "format": lpips.FORMAT},
                "vgg/conv2_1/bias: expected float"),
      "negative": ({**flat, "lin/relu1_2": -np.ones(4, np.float32), "format": lpips.FORMAT}, "non-negative"),
      "nan": ({**flat, "vgg/conv1_1/bias": np.full(4, np.nan, np.float32), "format": lpips.FORMAT}, "finite"),
  }
  for name, (content, msg) in cases.items():
    bad = str(tmp_path / f"{name}.npz")
    np.savez(bad, **content)
    with pytest.raises(ValueError, match=msg):
      lpips.load(bad, BLOCKS)


def test_conversion_from_torch_state_dict_layouts(params):
  # The same weights as a torchvision VGG16 (features.N, OIHW) state dict and as an lpips.LPIPS one
  # (net.sliceK.N, lin{i}.model.1.weight [1, C, 1, 1], repeated as lins.{i}); as numpy, no torch needed.
  tv, lp = {}, {}
  for name, idx in zip(lpips.conv_names(BLOCKS), lpips.TORCHVISION_CONV_INDEX):
    w = params["vgg"][name]["kernel"].transpose(3, 2, 0, 1)
    b = params["vgg"][name]["bias"]
    tv[f"features.{idx}.weight"], tv[f"features.{idx}.bias"] = w, b
    k = 1 + sum(idx >= s for s in (4, 9, 16, 23))
    lp[f"net.slice{k}.{idx}.weight"], lp[f"net.slice{k}.{idx}.bias"] = w, b
  tv["classifier.0.weight"] = np.zeros((2, 2), np.float32)  # ignored
  lins = {}
  for i, layer in enumerate(lpips.LAYERS):
    lins[f"lin{i}.model.1.weight"] = lins[f"lins.{i}.model.1.weight"] = params["lin"][layer].reshape(1, -1, 1, 1)
  lp.update(lins, **{"scaling_layer.shift": np.asarray(lpips.SHIFT).reshape(1, 3, 1, 1)})
  for got in (lpips.from_state_dicts(tv, lins, BLOCKS), lpips.from_state_dicts(lp, blocks=BLOCKS)):
    jax.tree.map(np.testing.assert_array_equal, got, params)
  with pytest.raises(ValueError, match="no|found none"):
    lpips.from_state_dicts(tv, blocks=BLOCKS)  # no linear layers anywhere
  with pytest.raises(ValueError, match=r"missing \[28\]"):
    lpips.from_state_dicts({k: v for k, v in tv.items() if not k.startswith("features.28")}, lins, BLOCKS)
  with pytest.raises(ValueError, match="scaling_layer.shift"):
    lpips.from_state_dicts({**lp, "scaling_layer.shift": np.zeros((1, 3, 1, 1))}, blocks=BLOCKS)


def test_flop_count_matches_vgg16_at_224():
  # VGG16's conv trunk is ~15.3 GMACs at 224 x 224 (the 13 convs; the classifier adds ~0.1).
  assert abs(lpips.vgg_forward_flops(224, 224) / 2 / 1e9 - 15.35) < 0.05
