"""LPIPS, the learned perceptual image distance (Zhang et al. 2018, "The Unreasonable Effectiveness of
Deep Features as a Perceptual Metric"), VGG16 variant, as a pure Flax function.

The paper's image reconstruction loss is MSE + LPIPS (DynVLA Section 3.1, Appendix B); the LPIPS
authors recommend the VGG16 variant as a training loss. For images x, y (RGB in [-1, 1]):

    LPIPS(x, y) = sum_l  mean_{h,w}  sum_c  w_l[c] * (f_l(x)[h, w, c] - f_l(y)[h, w, c])**2

where f_l are the VGG16 features at relu1_2, relu2_2, relu3_3, relu4_3 and relu5_3 of the input after
the LPIPS scaling layer ((x - shift) / scale, per channel), each unit-normalised over channels
(f / (||f||_2 + 1e-10)), and w_l >= 0 are the learned 1x1 "lin" weights. This follows the reference
``lpips.LPIPS(net='vgg', version='0.1')`` (the PyTorch ``lpips`` package) operation for operation; the
verification test (``make verify``, ``tests_verify/``) checks it against that package to 1e-4.

Einsum letters: B batch, H / W height / width, C channels.

Weights are never initialised here: pretrained VGG16 and LPIPS weights cannot be downloaded in this
project, so they come from a file (``save`` / ``load``, an ``.npz``) that ``experiments.convert_lpips``
writes from PyTorch checkpoints (torchvision's VGG16 and the ``lpips`` package's linear weights).
The params pytree is::

    {"vgg": {"conv1_1": {"kernel": [3, 3, 3, 64], "bias": [64]}, ..., "conv5_3": {...}},   # HWIO
     "lin": {"relu1_2": [64], "relu2_2": [128], "relu3_3": [256], "relu4_3": [512], "relu5_3": [512]}}

Inputs follow the project's perceptual-loss convention (``models.perceptual``): float images
[B, H, W, 3] in [0, 1] (H, W >= 16, so that relu5_3 keeps at least one pixel).
"""

from __future__ import annotations

import os
import re
from typing import Any, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

Params = Any

# Conv widths of VGG16's five blocks (torchvision ``vgg16().features``); LPIPS reads the last ReLU of each.
VGG16_BLOCKS: tuple[tuple[int, ...], ...] = ((64, 64), (128, 128), (256, 256, 256), (512, 512, 512),
                                             (512, 512, 512))
LAYERS: tuple[str, ...] = ("relu1_2", "relu2_2", "relu3_3", "relu4_3", "relu5_3")
# The LPIPS scaling layer (lpips.ScalingLayer): maps [-1, 1] RGB to the ImageNet-normalised input VGG expects.
SHIFT: tuple[float, float, float] = (-0.030, -0.088, -0.188)
SCALE: tuple[float, float, float] = (0.458, 0.448, 0.450)
EPS = 1e-10  # lpips.normalize_tensor's eps
FORMAT = "dynvla-lpips-vgg16/1"  # stored in the weights file under "format"
MIN_SIZE = 16  # four 2x2 max-pools before relu5_3

HOW_TO_GET = (
    "LPIPS needs pretrained weights, which cannot be downloaded here: convert them once with "
    "`python -m experiments.convert_lpips --vgg VGG16.pth --out lpips_vgg.npz` (VGG16.pth: torchvision's "
    "ImageNet VGG16 state dict, e.g. vgg16-397923af.pth; the linear layers come from the `lpips` package "
    "if it is installed, or from --lin LPIPS_vgg.pth) and pass that file (--lpips-weights lpips_vgg.npz)")


def conv_names(blocks: tuple[tuple[int, ...], ...] = VGG16_BLOCKS) -> tuple[str, ...]:
  return tuple(f"conv{b + 1}_{i + 1}" for b, widths in enumerate(blocks) for i in range(len(widths)))


def param_shapes(blocks: tuple[tuple[int, ...], ...] = VGG16_BLOCKS) -> dict[str, tuple[int, ...]]:
  """The expected {"/"-joined path: shape} of a params tree for VGG blocks ``blocks``."""
  shapes, c_in = {}, 3
  for b, widths in enumerate(blocks):
    for i, c in enumerate(widths):
      shapes[f"vgg/conv{b + 1}_{i + 1}/kernel"] = (3, 3, c_in, c)
      shapes[f"vgg/conv{b + 1}_{i + 1}/bias"] = (c,)
      c_in = c
    shapes[f"lin/{LAYERS[b]}"] = (widths[-1],)
  return shapes


class VGG16Features(nn.Module):
  """VGG16's conv trunk up to relu5_3; returns the last ReLU output of each block (NHWC)."""

  blocks: tuple[tuple[int, ...], ...] = VGG16_BLOCKS  # conv widths per block (VGG16's by default)

  @nn.compact
  def __call__(self, x: jax.Array) -> list[jax.Array]:
    feats = []
    for b, widths in enumerate(self.blocks):
      if b:
        x = _max_pool_2x2(x)
      for i, c in enumerate(widths):
        # padding=1 on a 3x3 kernel (zeros), as torchvision's Conv2d(..., padding=1).
        x = nn.relu(nn.Conv(c, (3, 3), padding=((1, 1), (1, 1)), name=f"conv{b + 1}_{i + 1}")(x))
      feats.append(x)
    return feats


def _max_pool_2x2(x: jax.Array) -> jax.Array:
  """torchvision's MaxPool2d(2, 2) (floor mode: odd sizes drop their last row / column) on NHWC.

  Written as a reshape + max rather than ``nn.max_pool``: XLA:CPU's gradient of reduce_window
  (select-and-scatter) runs ~3.5x slower here. The two differ only in how a tie shares its gradient.
  """
  b, h, w, c = x.shape
  x = x[:, :h // 2 * 2, :w // 2 * 2]
  return jnp.max(x.reshape(b, h // 2, 2, w // 2, 2, c), axis=(2, 4))


def _unit_normalize(f: jax.Array) -> jax.Array:
  """f / (||f||_2 over channels + EPS), with a finite gradient where a feature vector is all zero.

  sqrt's derivative at 0 is infinite; the double ``where`` keeps the reference's value (0 / EPS = 0)
  and gives a zero gradient there instead of NaN.
  """
  s = jnp.sum(f * f, axis=-1, keepdims=True)
  pos = s > 0
  norm = jnp.where(pos, jnp.sqrt(jnp.where(pos, s, 1.0)), 0.0)
  return f / (norm + EPS)


def blocks_of(params: Params) -> tuple[tuple[int, ...], ...]:
  """The VGG block widths a params tree holds (read off its kernels' shapes)."""
  vgg = params["vgg"]
  out: list[list[int]] = [[] for _ in LAYERS]
  for name in sorted(vgg, key=lambda n: tuple(int(v) for v in re.findall(r"\d+", n))):
    b = int(name[4]) - 1
    out[b].append(int(vgg[name]["kernel"].shape[-1]))
  return tuple(tuple(w) for w in out)


def lpips_per_layer(params: Params, x: jax.Array, y: jax.Array) -> jax.Array:
  """Per-layer LPIPS distances [B, 5] of images ``x``, ``y`` [B, H, W, 3] in [0, 1]."""
  if x.shape != y.shape or x.ndim != 4 or x.shape[-1] != 3:
    raise ValueError(f"lpips: expected two images [B, H, W, 3] of one shape, got {x.shape} and {y.shape}")
  if min(x.shape[1:3]) < MIN_SIZE:
    raise ValueError(f"lpips: expected H, W >= {MIN_SIZE}, got {x.shape[1:3]}")
  shift, scale = jnp.asarray(SHIFT, jnp.float32), jnp.asarray(SCALE, jnp.float32)
  net = VGG16Features(blocks_of(params))

  def features(img):
    img = (2.0 * img.astype(jnp.float32) - 1.0 - shift) / scale  # [0, 1] -> [-1, 1] -> scaling layer
    return net.apply({"params": params["vgg"]}, img)

  # Two trunk passes rather than one over the concatenation: under jax.grad the target's pass needs no
  # backward (it does not depend on the trained params), which the concatenated pass would pay for.
  dists = []
  for name, fx, fy in zip(LAYERS, features(x), features(y)):
    d = (_unit_normalize(fx) - _unit_normalize(fy)) ** 2
    # The 1x1 "lin" conv and the spatial mean commute (both linear): average first, then weigh channels.
    dists.append(jnp.einsum("bc,c->b", jnp.mean(d, axis=(1, 2)), params["lin"][name].astype(jnp.float32)))
  return jnp.stack(dists, axis=-1)


def lpips(params: Params, x: jax.Array, y: jax.Array) -> jax.Array:
  """LPIPS distance [B] (lower is more similar) of images ``x``, ``y`` [B, H, W, 3] in [0, 1]."""
  return jnp.sum(lpips_per_layer(params, x, y), axis=-1)


def vgg_forward_flops(height: int, width: int, blocks: tuple[tuple[int, ...], ...] = VGG16_BLOCKS) -> int:
  """Conv FLOPs (2 per multiply-add) of one trunk pass on an H x W image."""
  flops, c_in, h, w = 0, 3, height, width
  for b, widths in enumerate(blocks):
    if b:
      h, w = h // 2, w // 2
    for c in widths:
      flops += 2 * h * w * 9 * c_in * c
      c_in = c
  return flops


# Weights file ---------------------------------------------------------------------------------------
def _flatten(params: Params) -> dict[str, np.ndarray]:
  out = {}
  for name, conv in params["vgg"].items():
    for k, v in conv.items():
      out[f"vgg/{name}/{k}"] = np.asarray(v)
  for name, v in params["lin"].items():
    out[f"lin/{name}"] = np.asarray(v)
  return out


def validate(flat: Mapping[str, np.ndarray], blocks: tuple[tuple[int, ...], ...] = VGG16_BLOCKS,
             source: str = "params") -> None:
  """ValueError naming ``source`` and the offending key unless ``flat`` is a valid LPIPS params set."""
  want = param_shapes(blocks)
  missing, unexpected = sorted(set(want) - set(flat)), sorted(set(flat) - set(want))
  if missing or unexpected:
    raise ValueError(f"{source}: expected the LPIPS-VGG16 keys {sorted(want)}; missing {missing}, "
                     f"unexpected {unexpected}")
  for k, shape in want.items():
    v = flat[k]
    if tuple(v.shape) != shape or not np.issubdtype(v.dtype, np.floating):
      raise ValueError(f"{source}: {k}: expected float {list(shape)}, got {v.dtype} {list(v.shape)}")
    if not np.all(np.isfinite(v)):
      raise ValueError(f"{source}: {k}: expected finite values, got NaN or inf")
    if k.startswith("lin/") and np.any(v < 0):
      # LPIPS trains its linear layers under a clamp at 0; negative weights would let the "distance"
      # go negative and the loss reward differences.
      raise ValueError(f"{source}: {k}: expected non-negative linear weights, got min {float(v.min())}")


def unflatten(flat: Mapping[str, np.ndarray]) -> Params:
  params: dict[str, dict] = {"vgg": {}, "lin": {}}
  for k, v in flat.items():
    parts = k.split("/")
    if parts[0] == "vgg":
      params["vgg"].setdefault(parts[1], {})[parts[2]] = np.asarray(v, np.float32)
    else:
      params["lin"][parts[1]] = np.asarray(v, np.float32)
  return params


def save(path: str, params: Params, blocks: tuple[tuple[int, ...], ...] = VGG16_BLOCKS) -> str:
  """Write ``params`` (validated) to ``path`` (.npz, float32, written atomically); returns the path."""
  flat = {k: np.asarray(v, np.float32) for k, v in _flatten(params).items()}
  validate(flat, blocks, source=path)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  tmp = path + ".tmp.npz"
  np.savez(tmp, format=np.asarray(FORMAT), **flat)
  os.replace(tmp, path)
  return path


def load(path: str, blocks: tuple[tuple[int, ...], ...] = VGG16_BLOCKS) -> Params:
  """LPIPS params (numpy float32 pytree) from a file written by ``save``.

  Raises:
    FileNotFoundError: no such file (the message says how to make one).
    ValueError: the file is not an LPIPS weights file, or a key is missing, unexpected, of the wrong
      shape or dtype, non-finite, or (linear weights) negative; the message names the file and key.
  """
  if not path:
    raise ValueError(f"lpips: no weights file given. {HOW_TO_GET}")
  if not os.path.isfile(path):
    raise FileNotFoundError(f"lpips: weights file {path!r} not found. {HOW_TO_GET}")
  try:
    with np.load(path, allow_pickle=False) as z:
      flat = {k: z[k] for k in z.files}
  except Exception as e:  # zipfile / pickle / format errors all mean "not our file"
    raise ValueError(f"{path}: expected an LPIPS weights .npz (experiments.convert_lpips), could not read "
                     f"it: {type(e).__name__}: {e}") from e
  fmt = flat.pop("format", None)
  if fmt is None or str(fmt) != FORMAT:
    raise ValueError(f"{path}: expected format {FORMAT!r}, got {None if fmt is None else str(fmt)!r}")
  validate(flat, blocks, source=path)
  return unflatten(flat)


# Conversion from PyTorch state dicts (numpy arrays; experiments.convert_lpips reads the .pth files) --------
# Index of each conv in torchvision's ``vgg16().features`` (ReLUs and pools sit between them).
TORCHVISION_CONV_INDEX: tuple[int, ...] = (0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28)
_SLICE = re.compile(r"^(?:.*\.)?slice\d\.(\d+)\.(weight|bias)$")  # lpips.LPIPS: net.slice2.5.weight
_FEATURES = re.compile(r"^(?:.*\.)?features\.(\d+)\.(weight|bias)$")  # torchvision: features.5.weight
# lpips: lin0.model.1.weight [1, C, 1, 1] (its state dict also repeats them as lins.0.model.1.weight)
_LIN = re.compile(r"^(?:.*\.)?lin(?:s\.)?(\d)\.model\.\d+\.weight$")


def vgg_from_state_dict(state: Mapping[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
  """The ``params["vgg"]`` tree from a torchvision VGG16 or an ``lpips.LPIPS(net='vgg')`` state dict.

  Conv weights [O, I, kh, kw] become HWIO kernels [kh, kw, I, O]. Raises ValueError if a conv is missing.
  """
  by_index: dict[int, dict[str, np.ndarray]] = {}
  for k, v in state.items():
    m = _SLICE.match(k) or _FEATURES.match(k)
    if m:
      by_index.setdefault(int(m.group(1)), {})[m.group(2)] = np.asarray(v, np.float32)
  missing = [i for i in TORCHVISION_CONV_INDEX if set(by_index.get(i, {})) != {"weight", "bias"}]
  if missing:
    raise ValueError(f"VGG16 state dict: expected conv weight and bias at features index "
                     f"{list(TORCHVISION_CONV_INDEX)}, missing {missing} (got {len(state)} keys, e.g. "
                     f"{sorted(state)[:4]})")
  vgg = {}
  for name, i in zip(conv_names(), TORCHVISION_CONV_INDEX):
    w = by_index[i]["weight"]
    if w.ndim != 4:
      raise ValueError(f"VGG16 state dict: features.{i}.weight: expected [O, I, 3, 3], got {list(w.shape)}")
    vgg[name] = {"kernel": np.ascontiguousarray(w.transpose(2, 3, 1, 0)), "bias": by_index[i]["bias"]}
  return vgg


def lin_from_state_dict(state: Mapping[str, np.ndarray]) -> dict[str, np.ndarray] | None:
  """The ``params["lin"]`` tree from an LPIPS state dict (``lin{0..4}.model.*.weight``); None if absent."""
  lins = {}
  for k, v in state.items():
    m = _LIN.match(k)
    if m:
      lins[int(m.group(1))] = np.asarray(v, np.float32).reshape(-1)
  if not lins:
    return None
  if sorted(lins) != list(range(len(LAYERS))):
    raise ValueError(f"LPIPS state dict: expected lin0 .. lin4, got lin{sorted(lins)}")
  return {name: lins[i] for i, name in enumerate(LAYERS)}


def from_state_dicts(vgg_state: Mapping[str, np.ndarray], lin_state: Mapping[str, np.ndarray] | None = None,
                     blocks: tuple[tuple[int, ...], ...] = VGG16_BLOCKS) -> Params:
  """LPIPS params from PyTorch state dicts (as numpy), validated.

  Args:
    vgg_state: torchvision VGG16 (``features.N.*``) or a whole ``lpips.LPIPS(net='vgg')`` state dict
      (``net.sliceK.N.*``, which may hold the linear layers too).
    lin_state: the linear layers (``lin{0..4}.model.*.weight``, e.g. the ``lpips`` package's
      ``weights/v0.1/vgg.pth``); None to take them from ``vgg_state``.
    blocks: the conv widths the result must have (VGG16's; narrower ones in tests).
  """
  lin = lin_from_state_dict(lin_state) if lin_state is not None else lin_from_state_dict(vgg_state)
  if lin is None:
    raise ValueError("LPIPS linear weights: expected lin0 .. lin4 (lin{i}.model.*.weight) in the given "
                     "state dicts, found none")
  for key, want in (("scaling_layer.shift", SHIFT), ("scaling_layer.scale", SCALE)):
    if key in vgg_state and not np.allclose(np.ravel(vgg_state[key]), want, atol=1e-6):
      raise ValueError(f"LPIPS state dict: {key}: expected {want}, got {np.ravel(vgg_state[key]).tolist()}")
  params = {"vgg": vgg_from_state_dict(vgg_state), "lin": lin}
  validate(_flatten(params), blocks, source="converted weights")
  return params
