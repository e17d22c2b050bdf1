"""The Flax LPIPS (``dynvla_jax.models.lpips``, Zhang et al. 2018) against the reference ``lpips`` package.

Run by ``make verify`` in its own venv (torch 2.14.1, torchvision 0.29.1, lpips 0.1.4; never the main
install). Pretrained VGG16 weights cannot be downloaded here, so the reference network is built with a
random VGG16 trunk (``pnet_rand=True``, the package's own option) and its bundled, trained linear
layers; those same weights go through ``experiments.convert_lpips`` and the two implementations must
agree within 1e-4 on random image pairs, in value and (relative to its scale) in gradient.
"""

import json

import jax
import jax.numpy as jnp
import lpips as lpips_ref
import numpy as np
import pytest
import torch
import torchvision

from dynvla_jax.models import lpips as lpips_lib
from experiments import convert_lpips

TOL = 1e-4
# torchvision vgg16().features index ranges of the reference's five slices (lpips.pretrained_networks).
SLICES = ((1, range(0, 4)), (2, range(4, 9)), (3, range(9, 16)), (4, range(16, 23)), (5, range(23, 30)))


def _reference(seed):
  torch.manual_seed(seed)
  with pytest.warns(UserWarning):  # torchvision's deprecation of lpips' `pretrained=False` call
    net = lpips_ref.LPIPS(net="vgg", pnet_rand=True, pretrained=True, verbose=False)
  return net.eval()


def _pairs(shape, seed):
  """Image pairs in [0, 1], NHWC: noise pairs, and smooth images with a small perturbation."""
  rs = np.random.default_rng(seed)
  b, h, w = shape
  x = rs.uniform(0, 1, (b, h, w, 3)).astype(np.float32)
  y = rs.uniform(0, 1, (b, h, w, 3)).astype(np.float32)
  smooth = np.cumsum(rs.normal(0, 0.05, (b, h, w, 3)), axis=2).astype(np.float32)
  smooth = (smooth - smooth.min()) / (smooth.max() - smooth.min())
  near = np.clip(smooth + rs.normal(0, 0.03, smooth.shape), 0, 1).astype(np.float32)
  return np.concatenate([x, smooth]), np.concatenate([y, near])


def _torch_images(x):
  return torch.from_numpy(2.0 * x - 1.0).permute(0, 3, 1, 2).contiguous()


def _ref_value(net, x, y):
  with torch.no_grad():
    return net(_torch_images(x), _torch_images(y)).reshape(-1).numpy()


def _compare(net, params, shapes, label):
  f = jax.jit(lpips_lib.lpips)
  worst = 0.0
  for i, shape in enumerate(shapes):
    x, y = _pairs(shape, seed=i)
    want = _ref_value(net, x, y)
    got = np.asarray(f(params, x, y))
    diff = float(np.max(np.abs(got - want)))
    worst = max(worst, diff)
    print(json.dumps({"check": label, "shape": shape, "ref_range": [float(want.min()), float(want.max())],
                      "max_abs_diff": diff}))
    assert diff < TOL, (label, shape, want, got)
  return worst


def test_matches_reference_from_lpips_state_dict(tmp_path):
  # The whole reference network's state dict (random trunk + bundled lins) through the converter CLI.
  net = _reference(seed=0)
  torch.save(net.state_dict(), tmp_path / "lpips_vgg_rand.pth")
  assert convert_lpips.main(["--vgg", str(tmp_path / "lpips_vgg_rand.pth"), "--out", str(tmp_path / "w.npz")]) == 0
  params = lpips_lib.load(str(tmp_path / "w.npz"))
  worst = _compare(net, params, [(2, 64, 64), (2, 35, 50), (2, 32, 64), (2, 64, 128)], "lpips_state_dict")
  print(json.dumps({"check": "lpips_state_dict", "worst_max_abs_diff": worst}))


def test_matches_reference_from_torchvision_vgg_and_bundled_lins(tmp_path):
  # A torchvision-format VGG16 checkpoint (features.N.*; what a user brings) plus the lpips package's
  # bundled linear weights, found by the converter when --lin is omitted.
  torch.manual_seed(1)
  vgg = torchvision.models.vgg16(weights=None)
  feats = {k: v for k, v in vgg.state_dict().items() if k.startswith("features.")}  # skip the 500 MB head
  torch.save(feats, tmp_path / "vgg16_rand.pth")
  assert convert_lpips.bundled_lin_path() is not None
  convert_lpips.main(["--vgg", str(tmp_path / "vgg16_rand.pth"), "--out", str(tmp_path / "w.npz")])
  params = lpips_lib.load(str(tmp_path / "w.npz"))

  net = _reference(seed=2)  # other random trunk weights, then the torchvision ones loaded into its slices
  mapped = {}
  for k, v in feats.items():
    _, idx, kind = k.split(".")
    (slice_no,) = [s for s, r in SLICES if int(idx) in r]
    mapped[f"net.slice{slice_no}.{idx}.{kind}"] = v
  missing, unexpected = net.load_state_dict(mapped, strict=False)
  assert not unexpected and not [k for k in missing if k.startswith("net.")]
  worst = _compare(net, params, [(2, 48, 48), (2, 33, 70)], "torchvision_vgg+bundled_lin")
  print(json.dumps({"check": "torchvision_vgg+bundled_lin", "worst_max_abs_diff": worst}))


def test_gradient_matches_reference(tmp_path):
  # What training uses is the gradient w.r.t. the predicted image. The reference runs in float64 here:
  # in float32 the torch gradient itself is off by ~3e-3 of its scale on near-identical pairs (measured
  # against its own float64 run), while the Flax float32 gradient stays within ~1e-5.
  net = _reference(seed=3)
  torch.save(net.state_dict(), tmp_path / "ref.pth")
  convert_lpips.main(["--vgg", str(tmp_path / "ref.pth"), "--out", str(tmp_path / "w.npz")])
  params = lpips_lib.load(str(tmp_path / "w.npz"))
  x, y = _pairs((2, 32, 48), seed=7)
  net = net.double()
  xt = _torch_images(x.astype(np.float64)).requires_grad_(True)
  value = net(xt, _torch_images(y.astype(np.float64))).reshape(-1)
  value.sum().backward()
  want = xt.grad.permute(0, 2, 3, 1).numpy() * 2.0  # d/dx01 = 2 d/dx(-1..1)
  # Weights and target as jit arguments: closed over, XLA would constant-fold the target's trunk.
  grad_fn = jax.jit(jax.value_and_grad(lambda a, p, b: jnp.sum(lpips_lib.lpips(p, a, b))))
  got_value, got = grad_fn(x, params, y)
  scale = float(np.max(np.abs(want)))
  diff = float(np.max(np.abs(np.asarray(got) - want)))
  value_diff = abs(float(got_value) - float(value.sum().detach()))
  print(json.dumps({"check": "gradient_vs_float64_reference", "max_abs_grad": scale, "max_abs_diff": diff,
                    "relative": diff / scale, "value_sum_diff": value_diff}))
  assert np.all(np.isfinite(np.asarray(got)))
  assert diff < TOL * scale and value_diff < TOL
