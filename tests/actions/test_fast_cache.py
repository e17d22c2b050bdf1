"""Tests of the FAST token cache (dynvla_jax.actions.cache) and of the FAST stage (experiment, CLI)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from dynvla_jax.actions import cache, experiment, fast, synthetic
from experiments import fast as fast_cli


@pytest.fixture(scope="module")
def tok():
  return fast.fit(synthetic.trajectories(256, seed=0), fast.get_config("tiny"))


def test_encode_cached_writes_then_reads(tok, tmp_path, monkeypatch):
  data = synthetic.trajectories(64, seed=5)
  path = tmp_path / "sub" / "train.npz"
  ids, lengths = cache.encode_cached(tok, data, path)
  ref_ids, ref_lengths = tok.encode_batch(data)
  np.testing.assert_array_equal(ids, ref_ids)
  np.testing.assert_array_equal(lengths, ref_lengths)
  assert os.listdir(path.parent) == ["train.npz"]  # no temporary file left behind

  def boom(*a, **k):
    raise AssertionError("re-encoded although the cache holds this result")

  monkeypatch.setattr(fast.FastTokenizer, "encode_batch", boom)
  ids2, lengths2 = cache.encode_cached(tok, data, path)
  np.testing.assert_array_equal(ids2, ids)
  np.testing.assert_array_equal(lengths2, lengths)


def test_encode_cached_reencodes_on_new_data_or_tokenizer(tok, tmp_path):
  path = tmp_path / "c.npz"
  a = synthetic.trajectories(32, seed=1)
  cache.encode_cached(tok, a, path)
  key_a = cache.read_cache(path)[0]
  b = a.copy()
  b[0, 0, 0] += 0.5
  ids_b, _ = cache.encode_cached(tok, b, path)
  assert cache.read_cache(path)[0] != key_a
  np.testing.assert_array_equal(ids_b, tok.encode_batch(b)[0])
  other = fast.fit(synthetic.trajectories(256, seed=9), fast.get_config("tiny", scale=20.0))
  ids_o, _ = cache.encode_cached(other, b, path)
  np.testing.assert_array_equal(ids_o, other.encode_batch(b)[0])


@pytest.mark.parametrize("content", [b"", b"garbage, not a zip", None])
def test_corrupt_cache_names_the_file(tok, tmp_path, content):
  path = tmp_path / "bad.npz"
  if content is None:  # a valid npz without the expected arrays
    np.savez(path, something=np.zeros(3))
  else:
    path.write_bytes(content)
  with pytest.raises(cache.CacheError, match=str(path)):
    cache.encode_cached(tok, synthetic.trajectories(8), path)


def test_experiment_config_validation():
  with pytest.raises(ValueError, match="ExperimentConfig.source"):
    experiment.ExperimentConfig(source="navsim")
  with pytest.raises(ValueError, match="ExperimentConfig.scales"):
    experiment.ExperimentConfig(scales=())
  with pytest.raises(ValueError, match="unknown ExperimentConfig field"):
    experiment.get_experiment_config("tiny", nope=1)


def test_stage_on_synthetic_data(tmp_path):
  cfg = experiment.get_experiment_config("tiny", source="synthetic", num_train=256, num_test=64,
                                         scales=(5.0, 10.0, 20.0), compare=True,
                                         compare_scales=(10.0, 40.0))
  summary = experiment.main(cfg, str(tmp_path))
  on_disk = json.loads((tmp_path / "summary.json").read_text())
  assert on_disk["scales"].keys() == {"5", "10", "20"} == summary["scales"].keys()
  for row in on_disk["scales"].values():
    for k in ("tokens_mean", "tokens_max", "ade_m", "max_error_m"):
      assert np.isfinite(row[k])
  assert on_disk["naive_binning"]["tokens_per_trajectory"] == 24
  assert on_disk["saved_tokenizer_reproduces_ids"] is True
  assert set(on_disk["representations"]["by_representation"]) == set(fast.REPRESENTATIONS)
  assert (tmp_path / "fast_error_vs_tokens.png").stat().st_size > 1000
  tok = fast.load(tmp_path / "tokenizer")  # the workdir alone decodes its tokens
  assert tok.fingerprint == on_disk["tokenizer_fingerprint"]
  with pytest.raises(FileExistsError, match="overwrite"):
    experiment.main(cfg, str(tmp_path))


def test_cli(tmp_path, capsys):
  fast_cli.main(["--preset", "tiny", "--workdir", str(tmp_path), "--source", "synthetic",
                 "--num-train", "128", "--num-test", "32", "--scales", "10,20", "--scale", "20"])
  summary = json.loads((tmp_path / "summary.json").read_text())
  assert summary["default_scale"] == 20.0 and summary["scales"].keys() == {"10", "20"}
  assert '"ade_m"' in capsys.readouterr().out


def test_cli_dim_scale_and_no_bpe_reach_the_saved_tokenizer(tmp_path):
  fast_cli.main(["--preset", "tiny", "--workdir", str(tmp_path), "--source", "synthetic", "--num-train", "128",
                 "--num-test", "32", "--scales", "10", "--no-bpe", "--dim-scale", "1,1,2"])
  saved = fast.load(tmp_path / "tokenizer")
  assert saved.config.bpe is False and saved.config.dim_scale == (1.0, 1.0, 2.0)
  np.testing.assert_allclose(saved.config.scales, [10.0, 10.0, 20.0])
