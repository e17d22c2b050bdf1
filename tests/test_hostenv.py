"""glibc malloc tunables for CPU runs (``dynvla_jax.hostenv``): which runs re-execute, with what."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

from dynvla_jax import hostenv

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FULL = hostenv.tunables_value()
LINUX = {"system": "linux", "libc": "glibc"}


def test_tunables_value_appends_only_what_is_missing():
  assert FULL == ":".join(f"{k}={v}" for k, v in hostenv.TUNABLES)
  mine = "glibc.malloc.arena_max=4:glibc.cpu.hwcaps=-AVX512F"
  got = hostenv.tunables_value(mine).split(":")
  assert got[:2] == mine.split(":")  # the user's settings first, unchanged
  assert "glibc.malloc.arena_max=1" not in got
  assert {"glibc.malloc.mmap_max=0", "glibc.malloc.trim_threshold=4294967295"} <= set(got)
  assert hostenv.tunables_value(FULL) == FULL


def test_reexec_env_only_where_it_applies():
  env = {"PATH": "/bin"}
  new = hostenv.reexec_env(env, **LINUX)
  assert new["GLIBC_TUNABLES"] == FULL and new["PATH"] == "/bin" and env == {"PATH": "/bin"}
  assert hostenv.reexec_env(new, **LINUX) is None  # the re-executed process runs as it is
  assert hostenv.reexec_env({"GLIBC_TUNABLES": FULL}, **LINUX) is None  # nothing to add
  assert hostenv.reexec_env({hostenv.OPT_OUT: "0"}, **LINUX) is None
  assert hostenv.reexec_env(env, system="darwin", libc="") is None
  assert hostenv.reexec_env(env, system="linux", libc="") is None  # musl


@pytest.mark.parametrize("argv,expected", [
    (["py", "-m", "experiments.sft", "--preset", "small"], True),
    (["py", "-u", "-X", "dev", "-Wdefault::DeprecationWarning", "-m", "experiments.pipeline"], True),
    (["py", "-m", "experiments"], True),
    (["py", "-m", "pytest", "-q"], False),
    (["py", "-m", "experimentsx.sft"], False),
    (["py", "-um", "experiments.sft"], True),
    (["py", "run.py", "-m", "experiments.sft"], False),  # a -m after the script is the script's
    (["py", "-c", "print()", "-m", "experiments.sft"], False),
    (["py", "-m"], False),
    (["py", "-c", "import experiments"], False),
])
def test_module_run(argv, expected):
  assert hostenv.module_run(argv, ("experiments",)) is expected


def test_reexec_outside_a_module_run_does_nothing(monkeypatch):
  calls = []
  monkeypatch.delenv("GLIBC_TUNABLES", raising=False)
  monkeypatch.delenv(hostenv.OPT_OUT, raising=False)
  hostenv.reexec("experiments", execve=lambda *a: calls.append(a))  # argv[0] is pytest's
  assert calls == []
  monkeypatch.setattr(sys, "argv", ["-m"])
  monkeypatch.setattr(sys, "orig_argv", [sys.executable, "-m", "experiments.sft", "--steps", "3"])
  hostenv.reexec("experiments", execve=lambda *a: calls.append(a))
  if not hostenv.applies(os.environ):
    assert calls == []
    return
  (exe, argv, env), = calls
  assert exe == sys.executable and argv == [sys.executable, "-m", "experiments.sft", "--steps", "3"]
  assert env["GLIBC_TUNABLES"] == FULL


@pytest.mark.skipif(not hostenv.applies({}), reason="needs Linux with glibc")
def test_a_module_run_restarts_once_with_the_tunables(tmp_path):
  """A real ``python -m pkg.mod`` run: the package's __init__ re-executes it with the tunables, the
  arguments and stdin pass through, and the opt-out and the user's own tunables are respected."""
  pkg = tmp_path / "probepkg"
  pkg.mkdir()
  (pkg / "__init__.py").write_text("from dynvla_jax import hostenv\nhostenv.reexec(__name__)\n")
  (pkg / "show.py").write_text(textwrap.dedent("""
      import json, os, sys
      print(json.dumps({"tunables": os.environ.get("GLIBC_TUNABLES"), "argv": sys.argv[1:],
                        "stdin": sys.stdin.read()}))
  """))
  base = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", hostenv.OPT_OUT)}
  base["PYTHONPATH"] = os.pathsep.join([str(tmp_path), REPO])

  def run(**env):
    out = subprocess.run([sys.executable, "-m", "probepkg.show", "a", "--b=1"], env={**base, **env},
                         input="ego", capture_output=True, text=True, check=True)
    return json.loads(out.stdout)

  got = run()
  assert got == {"tunables": FULL, "argv": ["a", "--b=1"], "stdin": "ego"}
  assert run(**{hostenv.OPT_OUT: "0"})["tunables"] is None
  assert run(GLIBC_TUNABLES="glibc.malloc.arena_max=2")["tunables"] == hostenv.tunables_value(
      "glibc.malloc.arena_max=2")
  # The shell helper prints the same value.
  shell = subprocess.run([sys.executable, "-m", "dynvla_jax.hostenv"], env=base, capture_output=True,
                         text=True, check=True)
  assert shell.stdout.strip() == FULL


def test_the_benchmark_times_a_real_train_step():
  """benchmarks.host_malloc's child trains the synthetic SFT task (a finite loss) and times it."""
  import argparse
  import math

  from benchmarks import host_malloc

  got = host_malloc.child(argparse.Namespace(preset="tiny", cot="dynamics", steps=2))
  assert set(got["loss_terms"]) == {"loss/dyn", "loss/act"}
  assert all(math.isfinite(v) for v in [got["loss"], *got["loss_terms"].values()])
  assert got["ms_per_step"] > 0 and got["minor_faults_per_step"] >= 0
