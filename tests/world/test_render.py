"""The camera shows the intent the agents signal: brake lamps and indicators of a vehicle ahead."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dynvla_jax.world import config as wconfig
from dynvla_jax.world import dataset
from dynvla_jax.world import render
from dynvla_jax.world import scenario
from dynvla_jax.world import schema

_SLOTS = 4  # boxes in the hand-made scene; all but the first are parked far out of view


@pytest.fixture(scope="module")
def small_camera():
  cfg = wconfig.get_world_config("small")
  road = scenario.sample(jax.random.PRNGKey(0), jnp.int32(0), cfg).road
  rays = jnp.asarray(render.camera_rays(cfg))

  @jax.jit
  def shoot(distance, brake, signal):
    """The ego at the origin facing +x, a 4.6 x 1.9 x 1.5 m car ``distance`` m straight ahead, rear on."""
    obj = jnp.full((7, _SLOTS), 1e4, jnp.float32).at[3:].set(1.0)
    obj = obj.at[:, 0].set(jnp.stack([distance, 0.0, 0.0, 4.6, 1.9, 0.0, 1.5]))
    kind = jnp.zeros(_SLOTS, jnp.int32).at[0].set(schema.VEHICLE)
    return render.render_camera(cfg, rays, jnp.zeros(3), obj, kind, jnp.zeros(_SLOTS, jnp.int32),
                                jnp.zeros(_SLOTS, bool).at[0].set(brake),
                                jnp.zeros(_SLOTS, jnp.int32).at[0].set(signal), road, jnp.int32(0))

  return shoot


def _changed(a, b):
  """[H, W] mask of the pixels whose colour differs clearly between two renders (sum of |dRGB| > 30 of 765)."""
  return np.abs(np.asarray(a, np.int32) - np.asarray(b, np.int32)).sum(-1) > 30


@pytest.mark.parametrize("distance,at_least", [(15.0, 12), (30.0, 4), (40.0, 1)])
def test_brake_lamps_are_readable_at_small(small_camera, distance, at_least):
  # The lamp cluster covers 35% of the rear face's height: at 64 x 128 pixels a braking leader changes
  # 18 / 8 / 2 pixels at 15 / 30 / 40 m (with the earlier 16% band: 4 / 2 / 0, too few to learn from).
  lit, dark = small_camera(distance, True, 0), small_camera(distance, False, 0)
  diff = _changed(lit, dark)
  assert diff.sum() >= at_least
  red = np.asarray(lit, np.int32)
  assert (red[diff, 0] > red[diff, 1] + 60).all()  # what changed turned red


def test_indicators_show_the_side(small_camera):
  # Seen from behind, the car's left is the image's left: the left indicator lights pixels left of centre.
  off = small_camera(15.0, False, 0)
  for signal, side in ((1, "left"), (2, "right")):
    on = small_camera(15.0, False, signal)
    cols = np.nonzero(_changed(on, off).any(0))[0]
    assert cols.size > 0, side
    centre = off.shape[1] / 2
    assert (cols < centre).all() if side == "left" else (cols >= centre).all(), (side, cols)


def test_world_version_is_in_the_cache_key(monkeypatch):
  # A renderer or generator change bumps WORLD_VERSION, and no cache of the older world is read again.
  cfg = wconfig.get_world_config("tiny")
  before = dataset.config_hash(cfg)
  monkeypatch.setattr(dataset, "WORLD_VERSION", dataset.WORLD_VERSION + 1)
  assert dataset.config_hash(cfg) != before
  assert dataset.world_identity(cfg)["world_version"] == dataset.WORLD_VERSION


def test_cache_file_names_the_split_and_hashes_the_key(monkeypatch, tmp_path):
  # One naming for every world-keyed cache (tokenizer clips, ego-MLP and SFT arrays): the key's
  # order does not matter, any value in it does, the world version included.
  cfg = wconfig.get_world_config("tiny")
  key = {"world": dataset.world_identity(cfg), "scene": True}
  path = dataset.cache_file(str(tmp_path), "ego", "train", 8, key)
  assert os.path.dirname(path) == str(tmp_path) and os.path.basename(path).startswith("ego_train_8_")
  assert path.endswith(".npz") and len(os.path.basename(path)) == len("ego_train_8_.npz") + 16
  assert dataset.cache_file(str(tmp_path), "ego", "train", 8, dict(reversed(key.items()))) == path
  assert dataset.cache_file(str(tmp_path), "ego", "train", 8, {**key, "scene": False}) != path
  # The split and size are in the hash too, not only in the name's prefix.
  assert os.path.basename(dataset.cache_file(str(tmp_path), "ego", "test", 8, key))[-20:] != path[-20:]
  monkeypatch.setattr(dataset, "WORLD_VERSION", dataset.WORLD_VERSION + 1)
  newer = {**key, "world": dataset.world_identity(cfg)}
  assert dataset.cache_file(str(tmp_path), "ego", "train", 8, newer) != path
