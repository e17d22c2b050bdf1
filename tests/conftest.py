"""Shared fixtures. Tests run on CPU with fixed PRNG keys; world batches are generated once per session."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# The suite's programs run a few tiny steps each, so its time is mostly XLA compilation; LLVM's
# optimisation passes are a large share of that. Off, the suite is about a fifth faster (measured on the
# RFT and tokenizer stage tests: 229 s -> 178 s) and every comparison a test makes is still between
# programs compiled with the same flags. A run that sets its own optimisation level keeps it.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
  os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import pytest  # noqa: E402


def _tiny_world_cfg():
  from dynvla_jax.world import config as wconfig
  return wconfig.get_world_config("tiny", gen_batch=16, num_train=64, num_val=16, num_test=32)


_TINY_BATCH = []  # the session's tiny batch, generated at most once (collection or first use)


def _tiny_batch():
  if not _TINY_BATCH:
    from dynvla_jax.world import dataset
    _TINY_BATCH.append(dataset.generate(_tiny_world_cfg(), "test", 0, 16))
  return _TINY_BATCH[0]


def pytest_collection_finish(session):
  """Start the 8-device child processes as soon as collection is done, when their checks were collected:
  they run beside the rest of the suite (which mostly keeps one core busy) instead of after it. They get
  the tiny batch this process generates anyway (``tiny_batch``), so that neither compiles the world."""
  if os.environ.get("PYTEST_XDIST_WORKER"):  # pytest-xdist (`make test`): the worker that runs them starts
    return  # them (every worker collects every test); the other worker keeps the second core busy meanwhile
  for item in session.items:
    if item.nodeid.startswith("tests/sharding/test_multi_device.py::test_on_eight_simulated_devices"):
      item.module.start_children(_tiny_batch())
      return


@pytest.fixture(scope="session")
def tiny_world_cfg():
  return _tiny_world_cfg()


@pytest.fixture(scope="session")
def tiny_batch():
  """The first 16 test samples (two per family) of the tiny world."""
  return _tiny_batch()


@pytest.fixture(scope="module")
def compilation_cache(tmp_path_factory):
  """JAX's persistent compilation cache in a temporary directory, for one test module.

  Modules that compile the same train step or decode loop several times (a run, then its resumption)
  use it so that the later compilations of an identical program are read back instead of rebuilt.
  """
  import jax
  from jax.experimental.compilation_cache import compilation_cache as cc

  old = {k: getattr(jax.config, k) for k in ("jax_persistent_cache_min_compile_time_secs",
                                             "jax_persistent_cache_min_entry_size_bytes")}
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
  cc.reset_cache()
  cc.set_cache_dir(str(tmp_path_factory.mktemp("jax_cache")))
  yield
  cc.reset_cache()
  jax.config.update("jax_compilation_cache_dir", None)
  for k, v in old.items():
    jax.config.update(k, v)
