"""Splits, batched iteration and the on-disk cache of the world; the interface real data plugs into.

Splits cannot overlap by construction: sample ``i`` of split ``s`` is generated from
``fold_in(PRNGKey(seed), 3 * i + SPLITS.index(s))``, and threefry's ``fold_in`` is injective in its
data for a fixed key, so distinct (split, index) pairs get distinct keys. The family of sample i is
``cfg.families[i % len(cfg.families)]``: every split, the synthetic navtest included, is balanced.

Real data (e.g. NAVSIM's front camera, BEV and trajectories converted to ``schema.Sample`` arrays)
plugs in through ``DrivingDataset``: anything with ``size(split)`` and ``batch(split, start, size)``
returning a ``schema.Sample`` of numpy arrays. ``ShardDataset`` reads a directory of shards written in
the cache format below, so a converter only has to write those files. Training code only ever calls
``iterate`` / ``DrivingDataset.batch``, never the generator.

Cache format: ``DIR/<split>-<config hash>/shard-00000.npz`` ... each holding ``shard_size`` samples as
the flattened ``Sample`` pytree (keys are the field paths, e.g. ``scene/agent_box``), plus
``manifest.json`` with the world config. Shards are written to a temporary name and renamed, so an
interrupted generation leaves only complete shards and resumes where it stopped; a shard that fails
to load raises ValueError naming the file.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any, Iterator, Mapping, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from dynvla_jax import files
from dynvla_jax.world import config as wconfig
from dynvla_jax.world import generate as gen
from dynvla_jax.world import schema


def scene_keys(cfg: wconfig.WorldConfig, split: str, start: int, size: int) -> tuple[jax.Array, np.ndarray]:
  """PRNG keys [size, 2] and family indices [size] of samples start .. start + size of ``split``."""
  wconfig.check_split(split)
  if start < 0 or size < 0:
    raise ValueError(f"start and size: expected >= 0, got start={start}, size={size}")
  idx = np.arange(start, start + size, dtype=np.int64)
  glob = 3 * idx + wconfig.SPLITS.index(split)
  if glob.size and glob.max() >= 2**32:
    raise ValueError(f"start + size: expected sample indices below {(2**32) // 3}, got {start + size}")
  base = jax.random.PRNGKey(cfg.seed)
  keys = jax.vmap(lambda g: jax.random.fold_in(base, g))(jnp.asarray(glob.astype(np.uint32)))
  fam_ids = np.array([wconfig.FAMILIES.index(f) for f in cfg.families], np.int32)
  return keys, fam_ids[idx % len(fam_ids)]


def _check_range(cfg: wconfig.WorldConfig, split: str, start: int, size: int) -> None:
  if split != "train" and start + size > cfg.split_size(split):
    raise ValueError(f"{split} split: expected samples within [0, {cfg.split_size(split)}), "
                     f"got [{start}, {start + size})")


def generate(cfg: wconfig.WorldConfig, split: str, start: int = 0, size: int | None = None) -> schema.Sample:
  """Samples start .. start + size of ``split`` as a ``Sample`` of numpy arrays (leading axis: size).

  ``size`` defaults to the rest of the split. Generation runs in compiled chunks of ``cfg.gen_batch``
  scenes (the last chunk is padded, so one compilation serves every call).
  """
  if size is None:
    size = cfg.split_size(split) - start
  _check_range(cfg, split, start, size)
  keys, fams = scene_keys(cfg, split, start, size)
  fn = gen.batch_generator(cfg)
  b = cfg.gen_batch
  chunks = []
  for lo in range(0, size, b):
    k, f = keys[lo:lo + b], fams[lo:lo + b]
    n = k.shape[0]
    if n < b:  # pad to the compiled batch size
      k = jnp.concatenate([k, jnp.repeat(k[-1:], b - n, axis=0)])
      f = np.concatenate([f, np.repeat(f[-1:], b - n)])
    out = jax.device_get(fn(k, jnp.asarray(f)))
    chunks.append(jax.tree.map(lambda x, n=n: x[:n], out))
  if not chunks:
    raise ValueError("size: expected >= 1 samples, got 0")
  return jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *chunks)


class DrivingDataset(Protocol):
  """What every stage reads. Implementations: ``WorldDataset`` (generated), ``ShardDataset`` (files)."""

  def size(self, split: str) -> int:
    ...

  def batch(self, split: str, start: int, size: int) -> schema.Sample:
    ...


class WorldDataset:
  """The procedural world, optionally through the on-disk cache (``cache_dir``)."""

  def __init__(self, cfg: wconfig.WorldConfig, cache_dir: str | None = None, shard_size: int | None = None):
    self.cfg = cfg
    self.cache_dir = cache_dir
    self.shard_size = shard_size or cfg.gen_batch * 4

  def size(self, split: str) -> int:
    return self.cfg.split_size(split)

  def batch(self, split: str, start: int, size: int) -> schema.Sample:
    if self.cache_dir is None:
      return generate(self.cfg, split, start, size)
    _check_range(self.cfg, split, start, size)
    ss = self.shard_size
    parts = []
    for shard in range(start // ss, (start + size - 1) // ss + 1):
      data = self._shard(split, shard)
      lo = max(start - shard * ss, 0)
      hi = min(start + size - shard * ss, ss)
      parts.append(jax.tree.map(lambda x, lo=lo, hi=hi: x[lo:hi], data))
    return jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *parts)

  def split_dir(self, split: str) -> str:
    return os.path.join(self.cache_dir, f"{split}-{config_hash(self.cfg)}")

  def _shard(self, split: str, shard: int) -> schema.Sample:
    d = self.split_dir(split)
    path = os.path.join(d, f"shard-{shard:05d}.npz")
    if not os.path.exists(path):
      os.makedirs(d, exist_ok=True)
      manifest = os.path.join(d, "manifest.json")
      if not os.path.exists(manifest):
        files.atomic_write_text(manifest, json.dumps({"config": _jsonable(self.cfg.to_dict()),
                                                 "shard_size": self.shard_size}, indent=1))
      data = generate(self.cfg, split, shard * self.shard_size, self._shard_len(split, shard))
      save_shard(path, data)
      return data
    return load_shard(path)

  def _shard_len(self, split: str, shard: int) -> int:
    if split == "train":
      return self.shard_size
    return min(self.shard_size, self.size(split) - shard * self.shard_size)

  def fill_cache(self, split: str, progress: bool = False) -> int:
    """Generate every missing shard of a (finite) split; returns the number of shards written."""
    n = (self.size(split) + self.shard_size - 1) // self.shard_size
    written = 0
    it = range(n)
    if progress:
      from tqdm import tqdm
      it = tqdm(it, desc=f"cache {split}", unit="shard")
    for shard in it:
      path = os.path.join(self.split_dir(split), f"shard-{shard:05d}.npz")
      if not os.path.exists(path):
        self._shard(split, shard)
        written += 1
    return written


class ShardDataset:
  """Samples stored as shards in the cache format (real data converted to ``schema.Sample``)."""

  def __init__(self, root: str):
    self.root = root
    self._index: dict[str, list[tuple[str, int]]] = {}

  def _files(self, split: str) -> list[tuple[str, int]]:
    if split not in self._index:
      d = os.path.join(self.root, split)
      if not os.path.isdir(d):
        raise ValueError(f"{split} split: expected a directory of shard-*.npz files at {d}")
      files = sorted(f for f in os.listdir(d) if f.startswith("shard-") and f.endswith(".npz"))
      self._index[split] = [(os.path.join(d, f), _shard_rows(os.path.join(d, f))) for f in files]
    return self._index[split]

  def size(self, split: str) -> int:
    return sum(n for _, n in self._files(split))

  def batch(self, split: str, start: int, size: int) -> schema.Sample:
    if start + size > self.size(split):
      raise ValueError(f"{split} split: expected samples within [0, {self.size(split)}), got [{start}, {start + size})")
    parts, offset = [], 0
    for path, n in self._files(split):
      lo, hi = max(start - offset, 0), min(start + size - offset, n)
      if lo < hi:
        data = load_shard(path)
        parts.append(jax.tree.map(lambda x, lo=lo, hi=hi: x[lo:hi], data))
      offset += n
    return jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *parts)


def iterate(cfg: wconfig.WorldConfig | None, split: str, batch_size: int, start: int = 0,
            num_batches: int | None = None, cache_dir: str | None = None,
            dataset: DrivingDataset | None = None) -> Iterator[schema.Sample]:
  """Consecutive batches of ``split`` from sample ``start``.

  The train split is endless (generated past ``num_train``); val and test stop at their end (a last
  partial batch is dropped, so every batch has ``batch_size`` samples). Pass ``dataset`` to read real
  data instead of the world.
  """
  if batch_size < 1:
    raise ValueError(f"batch_size: expected >= 1, got {batch_size}")
  ds = dataset if dataset is not None else WorldDataset(cfg, cache_dir)
  endless = split == "train" and isinstance(ds, WorldDataset)
  total = None if endless else ds.size(split)
  i, pos = 0, start
  while num_batches is None or i < num_batches:
    if total is not None and pos + batch_size > total:
      return
    yield ds.batch(split, pos, batch_size)
    pos += batch_size
    i += 1


# --- Shard files -----------------------------------------------------------------------------------

def _flatten(sample: schema.Sample) -> dict[str, np.ndarray]:
  leaves = jax.tree_util.tree_flatten_with_path(sample)[0]
  out = {}
  for path, leaf in leaves:
    name = "/".join(str(getattr(p, "name", p)) for p in path)
    out[name] = np.asarray(leaf)
  return out


def _dummy_sample() -> schema.Sample:
  import dataclasses as dc
  from dynvla_jax.world import roads
  z = np.zeros(())
  road = roads.RoadMap(**{f.name: z for f in dc.fields(roads.RoadMap)})
  scene = schema.Scene(**{f.name: (road if f.name == "road" else z) for f in dc.fields(schema.Scene)})
  return schema.Sample(**{f.name: (scene if f.name == "scene" else z) for f in dc.fields(schema.Sample)})


def save_shard(path: str, sample: schema.Sample) -> None:
  """Write a shard atomically (temporary file, then rename)."""
  files.atomic_write(path, lambda f: np.savez(f, **_flatten(sample)))


def load_shard(path: str) -> schema.Sample:
  """Read a shard; a missing field or a corrupt / truncated file raises ValueError naming the file."""
  names = list(_flatten(_dummy_sample()).keys())
  try:
    with np.load(path) as f:
      arrays = [f[n] for n in names]
  except Exception as e:  # zipfile.BadZipFile, KeyError, EOFError, ValueError, OSError ...
    raise ValueError(f"cache shard {path} is corrupt or incomplete ({type(e).__name__}: {e}); "
                     f"delete it to regenerate") from e
  rows = {a.shape[0] for a in arrays}
  if len(rows) != 1:
    raise ValueError(f"cache shard {path}: fields disagree on the number of samples: {sorted(rows)}")
  treedef = jax.tree_util.tree_structure(_dummy_sample())
  return jax.tree_util.tree_unflatten(treedef, arrays)


def _shard_rows(path: str) -> int:
  try:
    with np.load(path) as f:
      return int(f["family"].shape[0])
  except Exception as e:
    raise ValueError(f"shard {path} is corrupt or incomplete ({type(e).__name__}: {e})") from e


# What the generator and the renderer make of a config. Bump it with any change to either that alters
# the samples, so caches written by an earlier version are never read as the current world's.
# 2: larger tail-lamp clusters (brake lamps readable at `small`, 2026-12-23).
WORLD_VERSION = 2


def _jsonable(d):
  return json.loads(json.dumps(d, default=list))


def world_identity(cfg: wconfig.WorldConfig) -> dict:
  """What a cache of the world's samples is keyed on: the config and WORLD_VERSION."""
  return dict(cfg.to_dict(), world_version=WORLD_VERSION)


def cache_file(cache_dir: str, prefix: str, split: str, size: int, key: Mapping[str, Any]) -> str:
  """CACHE_DIR/PREFIX_SPLIT_SIZE_HASH.npz for a cache of a split's first ``size`` samples, HASH the
  first 16 hex digits of the sha256 of the sorted JSON of ``key`` with ``split`` and ``size`` added
  (``key`` holds ``world_identity`` or whatever else identifies the source, plus what the cached
  arrays depend on)."""
  full = {**key, "split": split, "size": size}
  digest = hashlib.sha256(json.dumps(full, sort_keys=True, default=str).encode()).hexdigest()[:16]
  return os.path.join(cache_dir, f"{prefix}_{split}_{size}_{digest}.npz")


def config_hash(cfg: wconfig.WorldConfig) -> str:
  """Short hash of world_identity(cfg) (any change gives a new cache directory)."""
  d = world_identity(cfg)
  blob = json.dumps(_jsonable(d), sort_keys=True).encode()
  return hashlib.sha256(blob).hexdigest()[:12]
