"""Shared fixtures. Tests run on CPU with fixed PRNG keys; world batches are generated once per session."""

import fcntl
import functools
import hashlib
import os
import shutil
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# The suite's programs run a few tiny steps each, so its time is mostly XLA compilation; LLVM's
# optimisation passes are a large share of that. Off, the suite is about a fifth faster (measured on the
# RFT and tokenizer stage tests: 229 s -> 178 s) and every comparison a test makes is still between
# programs compiled with the same flags. A run that sets its own optimisation level keeps it.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
  os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

# The session's caches, shared by the pytest-xdist workers and the 8-device child processes (they inherit
# the environment) through one directory: the session's own, removed at the end, unless DYNVLA_TEST_CACHE
# names one to keep between runs (both caches are keyed by what they hold, so a kept one stays valid).
# - jax_cache/: JAX's persistent compilation cache. Many programs (the world generator, the PDM scorer, a
#   stage's train step when a test resumes its run) would otherwise be compiled again by each process and
#   by each test that rebuilds its jit wrappers. A hit returns the executable a miss would have built, so
#   no result changes. A size limit turns on JAX's file lock: no process reads an entry still being written.
# - world-DIGEST/: the tiny world's shards (``tiny_world``), generated once for the session instead of once
#   per test that reads them (DIGEST: of the world code, so a kept directory never serves an older world).
_CACHE_ENV = "DYNVLA_TEST_CACHE"
_OWN_CACHE = not os.environ.get(_CACHE_ENV)  # the session's first process, and no user-named directory
if _OWN_CACHE:
  os.environ[_CACHE_ENV] = tempfile.mkdtemp(prefix="dynvla_test_cache_")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.environ[_CACHE_ENV], "jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.05")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(16 << 30))

import pytest  # noqa: E402


def _tiny_world_cfg():
  from dynvla_jax.world import config as wconfig
  return wconfig.get_world_config("tiny", gen_batch=16, num_train=64, num_val=16, num_test=32)


def _world_code_digest() -> str:
  """A digest of the code that makes the world's samples: a kept DYNVLA_TEST_CACHE never serves shards of
  an older world generator (the shard cache itself is keyed by the world config only)."""
  root = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "dynvla_jax")
  h = hashlib.sha256()
  for package in ("world", "metrics"):  # the generator imports the PDM scorer's geometry
    for name in sorted(os.listdir(os.path.join(root, package))):
      if name.endswith(".py"):
        with open(os.path.join(root, package, name), "rb") as f:
          h.update(name.encode() + f.read())
  return h.hexdigest()[:16]


@functools.lru_cache(maxsize=None)
def _tiny_world():
  """One per process (the session fixture and the tiny batch share it)."""
  from dynvla_jax.world import dataset

  class SessionWorld(dataset.WorldDataset):
    """Reads under a lock shared by the session's processes: while one generates a shard the others
    wait for it instead of generating (and compiling the generator for) the same samples."""

    def batch(self, split, start, size):
      with open(self.cache_dir + ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        return super().batch(split, start, size)

  cache = os.path.join(os.environ[_CACHE_ENV], f"world-{_world_code_digest()}")
  return SessionWorld(_tiny_world_cfg(), cache_dir=cache)


_TINY_BATCH = []  # the session's tiny batch, read at most once per process (collection or first use)


def _tiny_batch():
  if not _TINY_BATCH:
    _TINY_BATCH.append(_tiny_world().batch("test", 0, 16))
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
def tiny_world():
  """The tiny world (``tiny_world_cfg``) through the session's shard cache: each split is generated once."""
  return _tiny_world()


@pytest.fixture(scope="session")
def tiny_batch():
  """The first 16 test samples (two per family) of the tiny world."""
  return _tiny_batch()


def pytest_unconfigure(config):
  if _OWN_CACHE:
    shutil.rmtree(os.environ[_CACHE_ENV], ignore_errors=True)
