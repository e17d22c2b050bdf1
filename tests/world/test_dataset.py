"""The on-disk cache, the iterator and the real-data interface."""

import os

import jax
import numpy as np
import pytest

from dynvla_jax import files
from dynvla_jax.world import dataset


def _same(a, b):
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(x, y)


def test_cache_round_trip_and_resume(tmp_path, tiny_world_cfg, tiny_batch):
  ds = dataset.WorldDataset(tiny_world_cfg, cache_dir=str(tmp_path), shard_size=8)
  _same(ds.batch("test", 0, 16), tiny_batch)  # generated, then written
  d = ds.split_dir("test")
  assert sorted(os.listdir(d)) == ["manifest.json", "shard-00000.npz", "shard-00001.npz"]
  _same(ds.batch("test", 3, 10), jax.tree.map(lambda x: x[3:13], tiny_batch))  # read back across shards
  # An interrupted fill resumes: only the missing shards are generated.
  os.remove(os.path.join(d, "shard-00001.npz"))
  assert ds.fill_cache("test") == 3  # shards 1, 2, 3 of the 32-sample split
  assert ds.fill_cache("test") == 0


def test_corrupt_shard_names_the_file(tmp_path, tiny_world_cfg):
  ds = dataset.WorldDataset(tiny_world_cfg, cache_dir=str(tmp_path), shard_size=8)
  ds.batch("test", 0, 8)
  path = os.path.join(ds.split_dir("test"), "shard-00000.npz")
  with open(path, "r+b") as f:
    f.truncate(os.path.getsize(path) // 2)
  with pytest.raises(ValueError, match="shard-00000.npz"):
    ds.batch("test", 0, 8)


def test_shard_dataset_reads_converted_data(tmp_path, tiny_batch):
  os.makedirs(tmp_path / "test")
  dataset.save_shard(str(tmp_path / "test" / "shard-00000.npz"), jax.tree.map(lambda x: x[:10], tiny_batch))
  dataset.save_shard(str(tmp_path / "test" / "shard-00001.npz"), jax.tree.map(lambda x: x[10:], tiny_batch))
  real = dataset.ShardDataset(str(tmp_path))
  assert real.size("test") == 16
  _same(real.batch("test", 8, 4), jax.tree.map(lambda x: x[8:12], tiny_batch))
  batches = list(dataset.iterate(None, "test", 5, dataset=real))
  assert len(batches) == 3 and batches[0].images.shape[0] == 5
  with pytest.raises(ValueError, match="directory"):
    real.batch("val", 0, 1)


def test_iterate_world(tiny_world_cfg, tiny_batch):
  it = dataset.iterate(tiny_world_cfg, "test", 8)
  first = next(it)
  _same(first, jax.tree.map(lambda x: x[:8], tiny_batch))
  assert len(list(it)) == 3  # 32 test samples: 4 batches of 8
  train = dataset.iterate(tiny_world_cfg, "train", 4, start=62, num_batches=2)  # train runs past num_train
  assert [b.family.shape[0] for b in train] == [4, 4]
  with pytest.raises(ValueError, match="batch_size"):
    next(dataset.iterate(tiny_world_cfg, "test", 0))


def test_atomic_write_keeps_the_old_file_when_the_writer_fails(tmp_path):
  path = str(tmp_path / "shard.bin")
  files.atomic_write(path, lambda f: f.write(b"old"))

  def fails_half_way(f):
    f.write(b"partial")
    raise RuntimeError("disk full")

  with pytest.raises(RuntimeError, match="disk full"):
    files.atomic_write(path, fails_half_way)
  with open(path, "rb") as f:
    assert f.read() == b"old"
  assert os.listdir(tmp_path) == ["shard.bin"]  # no temporary file left behind
  assert os.stat(path).st_mode & 0o777 == 0o644  # readable like any other output, not mkstemp's 0o600
