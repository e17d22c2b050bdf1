"""Encode a whole split with FAST once and keep the ids on disk (DynVLA SFT / RFT, Pertsch et al. 2025).

DynVLA's SFT stage (seeds/000_4e724676378177d8.txt, App. B) supervises FAST action tokens for every
training sample. BPE encoding is host-side Python/Rust work, so it is done once per (tokenizer, data)
pair and cached as an ``.npz`` holding the padded ids [N, T * D], the lengths [N] and the key. The key
is a sha256 of the tokenizer's fingerprint, the trajectories' bytes and the padding id: a new
tokenizer or new data re-encodes and replaces the file; a stale file is never read as current.

Writes are atomic (a temporary file in the same directory, then ``os.replace``), so an interrupted job
never leaves a half-written cache behind. A file that exists but cannot be read is a ``CacheError``
naming the file: it is never silently re-encoded over, so a disk or copy problem is seen.
"""

from __future__ import annotations

import hashlib
import os
import zipfile
from typing import Any

import numpy as np

from dynvla_jax import files
from dynvla_jax.actions import fast

_CACHE_VERSION = 1


class CacheError(ValueError):
  """A FAST token cache file exists but is unreadable or malformed."""


def data_hash(trajectories: Any) -> str:
  """sha256 of a float32 trajectory array: shape and bytes (C order)."""
  arr = np.ascontiguousarray(np.asarray(trajectories, np.float32))
  h = hashlib.sha256(f"{arr.shape}|float32|".encode())
  h.update(arr.tobytes())
  return h.hexdigest()


def cache_key(tokenizer: fast.FastTokenizer, trajectories: Any, pad_id: int = -1) -> str:
  """The content key of ``encode_cached``: tokenizer, data and padding id together."""
  text = f"v{_CACHE_VERSION}|{tokenizer.fingerprint}|{data_hash(trajectories)}|pad={int(pad_id)}"
  return hashlib.sha256(text.encode()).hexdigest()


def read_cache(path: str | os.PathLike) -> tuple[str, np.ndarray, np.ndarray]:
  """(key, ids int32 [N, L], lengths int32 [N]) from a cache file; ``CacheError`` if it is malformed."""
  path = os.fspath(path)
  try:
    with np.load(path, allow_pickle=False) as z:
      key = str(z["key"])
      ids = np.asarray(z["ids"], np.int32)
      lengths = np.asarray(z["lengths"], np.int32)
  except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
    raise CacheError(f"{path}: corrupt or unreadable FAST token cache ({type(e).__name__}: {e}); "
                     f"delete it to re-encode") from e
  if ids.ndim != 2 or lengths.shape != (ids.shape[0],) or np.any(lengths < 0) \
      or np.any(lengths > ids.shape[1]):
    raise CacheError(f"{path}: malformed FAST token cache (ids {ids.shape}, lengths {lengths.shape}); "
                     f"delete it to re-encode")
  return key, ids, lengths


def encode_cached(tokenizer: fast.FastTokenizer, trajectories: Any, cache_path: str | os.PathLike,
                  pad_id: int = -1) -> tuple[np.ndarray, np.ndarray]:
  """``tokenizer.encode_batch(trajectories)``, read from ``cache_path`` when it holds this exact result.

  Args:
    tokenizer: the fitted FAST tokenizer.
    trajectories: float [N, 8, 3].
    cache_path: the ``.npz`` file; its directory is created if needed.
    pad_id: filler after each sequence's end.

  Returns:
    (ids int32 [N, T * D], lengths int32 [N]).

  Raises:
    CacheError: ``cache_path`` exists but is corrupt (the message names the file).
  """
  path = os.fspath(cache_path)
  key = cache_key(tokenizer, trajectories, pad_id)
  if os.path.exists(path):
    cached_key, ids, lengths = read_cache(path)
    if cached_key == key:
      return ids, lengths
  ids, lengths = tokenizer.encode_batch(trajectories, pad_id=pad_id)
  directory = os.path.dirname(os.path.abspath(path))
  os.makedirs(directory, exist_ok=True)
  files.atomic_write(path, lambda f: np.savez(f, key=np.array(key), ids=ids, lengths=lengths))
  return ids, lengths
