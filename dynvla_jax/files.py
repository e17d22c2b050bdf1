"""Writing files so that an interrupted or concurrent writer never leaves a partial one."""

from __future__ import annotations

import os
import tempfile
from typing import IO, Callable


def atomic_write(path: str, write: Callable[[IO[bytes]], object]) -> None:
  """``write(f)`` into a temporary file of this process beside ``path``, then rename it onto ``path``.

  A reader sees the old file or the whole new one, never a partial one; processes writing the same path
  at once (e.g. runs sharing one cache directory) each write their own temporary file. The directory
  must exist.
  """
  fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)), prefix=os.path.basename(path) + ".",
                             suffix=".tmp")
  try:
    with os.fdopen(fd, "wb") as f:
      write(f)
      f.flush()
      os.fsync(f.fileno())
    os.chmod(tmp, 0o644)  # mkstemp makes the file private; a cache is shared like any other output
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.remove(tmp)
    raise


def atomic_write_text(path: str, text: str) -> None:
  """``atomic_write`` of a UTF-8 text."""
  atomic_write(path, lambda f: f.write(text.encode("utf-8")))
