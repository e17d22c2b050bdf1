"""Process settings a CPU run needs before it starts: glibc's malloc tunables.

XLA:CPU allocates the buffers of every execution afresh and frees them when it ends. Under glibc's
defaults the large ones are ``mmap``-ed and ``munmap``-ed each time (or trimmed off a thread's arena),
so every train step touches its whole working set as new pages: at `small` the SFT step took 43 k minor
page faults and 0.14 s of kernel time per step, against 0.42 s of user time, on 2 cores. With

    GLIBC_TUNABLES=glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=4294967295:glibc.malloc.arena_max=1

every allocation comes from one heap that is never returned to the system, so a step reuses the
pages of the last one: no page faults and 5 ms of kernel time per step, 201-218 ms per step against
239-246 ms (``python -m benchmarks.host_malloc``), and the preset's SFT run in 6:04-6:47 against
6:47-8:35 without (README, "Host memory on CPU"). The numerics do not change: the same ops run on the
same values.

glibc reads ``GLIBC_TUNABLES`` only when a process starts, so it cannot be set from Python inside the
process that needs it. ``reexec`` (called by ``experiments/__init__.py`` and ``benchmarks/__init__.py``,
so before JAX is imported) re-executes ``python -m experiments.X ...`` once with the tunables added;
``python -m dynvla_jax.hostenv`` prints the value for a shell (the Makefile's ``make test`` uses it).
A tunable already in ``GLIBC_TUNABLES`` keeps its value; ``DYNVLA_MALLOC_TUNABLES=0`` turns all of
this off. Outside Linux with glibc nothing changes.
"""

from __future__ import annotations

import os
import platform
import sys
from collections.abc import Callable, Mapping, Sequence

TUNABLES: tuple[tuple[str, str], ...] = (
    ("glibc.malloc.mmap_max", "0"),  # no mmap-ed chunks: large blocks come from the heap too
    ("glibc.malloc.trim_threshold", "4294967295"),  # never hand the heap's top back to the system
    ("glibc.malloc.arena_max", "1"),  # one arena: XLA's threads share the heap (thread arenas shrink)
)
OPT_OUT = "DYNVLA_MALLOC_TUNABLES"  # "0" leaves the environment as it is
_REEXECED = "DYNVLA_MALLOC_REEXEC"  # set in the re-executed process: never re-execute twice


def applies(env: Mapping[str, str], system: str | None = None, libc: str | None = None) -> bool:
  """Whether the tunables apply: Linux with glibc, and not opted out."""
  system = sys.platform if system is None else system
  libc = platform.libc_ver()[0] if libc is None else libc
  return system.startswith("linux") and libc == "glibc" and env.get(OPT_OUT, "1") != "0"


def tunables_value(current: str = "") -> str:
  """``current`` (a GLIBC_TUNABLES value) with every tunable of ``TUNABLES`` it does not set appended."""
  parts = [p for p in current.split(":") if p]
  have = {p.split("=", 1)[0] for p in parts}
  return ":".join(parts + [f"{k}={v}" for k, v in TUNABLES if k not in have])


def reexec_env(env: Mapping[str, str], **applies_kw: str) -> dict[str, str] | None:
  """The environment to re-execute with, or None when this process should run as it is."""
  if not applies(env, **applies_kw) or env.get(_REEXECED) == "1":
    return None
  current = env.get("GLIBC_TUNABLES", "")
  value = tunables_value(current)
  if value == current:
    return None
  return {**env, "GLIBC_TUNABLES": value, _REEXECED: "1"}


def module_run(orig_argv: Sequence[str], packages: Sequence[str]) -> bool:
  """Whether ``orig_argv`` is ``python [options] -m P.module ...`` for a package P of ``packages``."""
  i = 1
  while i < len(orig_argv):
    a = orig_argv[i]
    if a.startswith(("-W", "-X")):  # options with a value: attached (-Wignore) or the next argument
      i += 2 if a in ("-W", "-X") else 1
      continue
    if not a.startswith("-") or a == "-" or a.startswith("--") or "c" in a:
      return False  # a script, stdin, --help / --version, or -c CMD
    if a.endswith("m"):  # -m, or flags ending in it (-um)
      name = orig_argv[i + 1] if i + 1 < len(orig_argv) else ""
      return any(name == p or name.startswith(p + ".") for p in packages)
    i += 1
  return False


def reexec(package: str, execve: Callable[..., None] = os.execve) -> None:
  """Re-execute this ``python -m <package>.X`` run with the tunables, if they apply and are missing.

  Call at the top of a package's ``__init__``: under ``-m``, ``sys.argv[0]`` is ``"-m"`` while the
  module is being located, so importing the package anywhere else (pytest, another script) does
  nothing.
  """
  if not sys.argv or sys.argv[0] != "-m" or not module_run(sys.orig_argv, (package,)):
    return
  env = reexec_env(os.environ)
  if env is None:
    return
  sys.stdout.flush()
  sys.stderr.flush()
  execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)


if __name__ == "__main__":
  # The GLIBC_TUNABLES value for a shell: `GLIBC_TUNABLES="$(python -m dynvla_jax.hostenv)" cmd`.
  current = os.environ.get("GLIBC_TUNABLES", "")
  print(tunables_value(current) if applies(os.environ) else current)
