"""The reference checks of `make verify` (own venv with torch, torchvision and lpips; CPU only)."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
