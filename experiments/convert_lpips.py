"""Convert PyTorch LPIPS-VGG16 weights (Zhang et al. 2018) to the .npz file ``models.lpips.load`` reads.

    python -m experiments.convert_lpips --vgg VGG16.pth --out lpips_vgg.npz [--lin LPIPS_vgg.pth]

``--vgg``: torchvision's ImageNet VGG16 state dict (e.g. ``vgg16-397923af.pth``; ``features.N.*`` keys,
the classifier is ignored) or a whole ``lpips.LPIPS(net='vgg')`` state dict (``net.sliceK.N.*`` and
``linL.model.*`` keys). ``--lin``: the LPIPS linear layers; when omitted they are taken from ``--vgg`` if
it holds them, else from the ``lpips`` package's bundled ``weights/v0.1/vgg.pth`` (``pip install lpips``).
Pretrained weights cannot be downloaded from this project: bring VGG16.pth yourself.

Reading .pth files needs torch, imported here only (the main install has no torch; ``make verify``'s
venv has it).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys

import numpy as np

from dynvla_jax.models import lpips as lpips_lib


def read_state_dict(path: str) -> dict[str, np.ndarray]:
  """A PyTorch checkpoint's tensors as numpy arrays (``torch.load``, weights only, on the CPU)."""
  try:
    import torch
  except ImportError as e:
    raise SystemExit("convert_lpips: reading .pth files needs torch (not in the main install): run this in "
                     "`make verify`'s venv (.venv-verify/bin/python -m experiments.convert_lpips ...) or "
                     "`pip install torch`") from e
  state = torch.load(path, map_location="cpu", weights_only=True)
  if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
    state = state["state_dict"]
  if not isinstance(state, dict):
    raise ValueError(f"{path}: expected a state dict (name -> tensor), got {type(state).__name__}")
  return {k: v.detach().cpu().numpy() for k, v in state.items() if hasattr(v, "detach")}


def bundled_lin_path(version: str = "0.1") -> str | None:
  """The ``lpips`` package's own VGG linear weights file, found without importing the package."""
  spec = importlib.util.find_spec("lpips")
  if spec is None or not spec.submodule_search_locations:
    return None
  path = os.path.join(list(spec.submodule_search_locations)[0], "weights", f"v{version}", "vgg.pth")
  return path if os.path.isfile(path) else None


def convert(vgg: str, out: str, lin: str | None = None) -> dict:
  """Read ``vgg`` (and ``lin``), write ``out``; returns a small report."""
  vgg_state = read_state_dict(vgg)
  lin_state, lin_source = None, vgg
  if lin:
    lin_state, lin_source = read_state_dict(lin), lin
  elif lpips_lib.lin_from_state_dict(vgg_state) is None:
    lin_source = bundled_lin_path()
    if lin_source is None:
      raise SystemExit(f"convert_lpips: {vgg} holds no LPIPS linear layers; pass --lin LPIPS_vgg.pth or "
                       f"install the lpips package (its weights/v0.1/vgg.pth is used)")
    lin_state = read_state_dict(lin_source)
  params = lpips_lib.from_state_dicts(vgg_state, lin_state)
  lpips_lib.save(out, params)
  return {"out": out, "vgg": vgg, "lin": lin_source,
          "params": int(sum(np.size(x) for c in params["vgg"].values() for x in c.values())
                        + sum(np.size(x) for x in params["lin"].values()))}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--vgg", required=True, help="torchvision VGG16 or lpips.LPIPS(net='vgg') state dict (.pth)")
  p.add_argument("--lin", default=None, help="LPIPS linear weights (.pth); default: from --vgg or the lpips "
                                             "package's bundled weights/v0.1/vgg.pth")
  p.add_argument("--out", required=True, help="output .npz (models.lpips.load reads it)")
  args = p.parse_args(argv)
  print(json.dumps(convert(args.vgg, args.out, args.lin), indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
