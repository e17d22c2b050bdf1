"""The 8-device checks (``multi_device_checks.py``), run in child processes with simulated CPU devices.

``XLA_FLAGS=--xla_force_host_platform_device_count=8`` only takes effect before JAX starts, so the checks
run in two child pytest processes (RFT alone, everything else in the other, including the world
generator sharded over 8 devices against this process's one-device samples), started together so that
both CPU cores compile at once. The children compile with LLVM optimisation off
(``--xla_backend_optimization_level=0``): their programs run a few tiny steps, so the time is all
compilation, and they compare meshes against one device inside the same process. They start right
after collection (``conftest.pytest_collection_finish``) and run beside the rest of the suite. Each
test here reports one child test's outcome, with the child's output when it did not pass.

``test_two_processes_...`` is a multi-host run on one machine: two processes with 4 CPU devices each
(``jax.distributed`` over localhost, gloo collectives) share one mesh of 8 devices.
"""

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from dynvla_jax.train import metrics

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
CHILD = os.path.join(HERE, "multi_device_checks.py")
PROCESS = os.path.join(HERE, "multi_process_run.py")
CHILD_FLAGS = "--xla_force_host_platform_device_count=8"  # conftest already turns LLVM optimisation off
# Child process -> pytest -k expression (RFT's rollout + PDM program takes as long as the rest together).
GROUPS = {"rft": "test_rft", "others": "not test_rft"}
CHECKS = ("test_world_generation_sharded_matches_one_device", "test_tokenizer_meshes_match_one_device",
          "test_sft_meshes_match_one_device", "test_rft_steps_and_rollouts_match_one_device", "test_loop_resumes_a_sharded_run_on_another_mesh",
          "test_cli_mesh_flag_spans_the_devices")
TIMEOUT_S = 1200
SAMPLES_ENV = "DYNVLA_TEST_SAMPLES"  # a world shard (dataset.save_shard) holding the parent's tiny batch


def _outcomes(xml_path: str) -> dict[str, tuple[str, str]]:
  """{test name: (passed | failed | error | skipped, message)} from a junit XML report."""
  if not os.path.exists(xml_path):
    return {}
  out = {}
  for case in ET.parse(xml_path).getroot().iter("testcase"):
    outcome, message = "passed", ""
    for tag in ("failure", "error", "skipped"):
      node = case.find(tag)
      if node is not None:
        outcome = {"failure": "failed"}.get(tag, tag)
        message = (node.get("message") or "") + "\n" + (node.text or "")
        break
    out[case.get("name")] = (outcome, message)
  return out


_CHILDREN: dict[str, tuple[subprocess.Popen, str]] = {}  # group -> (process, junit XML path), once per session


def start_children(samples=None) -> None:
  """Start the child groups (idempotent). ``conftest.pytest_collection_finish`` calls this right after
  collection with the session's tiny batch, so that the children compile beside the rest of the suite
  and read the samples from a shard (``SAMPLES_ENV``) instead of each generating them (compiling the
  world's generator for 8 devices: ~30 s each); without ``samples`` they generate their own."""
  if _CHILDREN:
    return
  work = tempfile.mkdtemp(prefix="dynvla_multi_device_")
  env = {**os.environ, "JAX_PLATFORMS": "cpu",
         "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " " + CHILD_FLAGS).strip()}
  if samples is not None:
    from dynvla_jax.world import dataset

    path = os.path.join(work, "tiny_batch.npz")
    dataset.save_shard(path, samples)
    env[SAMPLES_ENV] = path
  for group, expr in GROUPS.items():
    xml = os.path.join(work, f"{group}.xml")
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-k", expr, f"--junitxml={xml}",
           "--basetemp", os.path.join(work, group), CHILD]
    _CHILDREN[group] = (subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                         stderr=subprocess.STDOUT, text=True), xml)


@pytest.fixture(scope="module")
def children(tiny_batch):
  """Wait for the child groups (started here if collection did not: under pytest-xdist, by the worker
  that runs this module); -> ({test: (outcome, message)}, {group: output})."""
  start_children(tiny_batch)
  outcomes, logs = {}, {}
  for group, (proc, xml) in _CHILDREN.items():
    try:
      logs[group], _ = proc.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
      proc.kill()
      logs[group] = proc.communicate()[0] + f"\n(killed after {TIMEOUT_S} s)"
    outcomes.update(_outcomes(xml))
  shutil.rmtree(os.path.dirname(next(iter(_CHILDREN.values()))[1]), ignore_errors=True)
  return outcomes, logs


@pytest.mark.parametrize("check", CHECKS)
def test_on_eight_simulated_devices(children, check):
  outcomes, logs = children
  outcome, message = outcomes.get(check, ("missing", ""))
  if outcome != "passed":
    tail = "\n".join(f"--- child {g} ---\n{log[-4000:]}" for g, log in logs.items())
    pytest.fail(f"{check}: {outcome} in the 8-device child\n{message[-4000:]}\n{tail}")


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("localhost", 0))
    return s.getsockname()[1]


def _run_processes(args: list[str], devices: int, processes: int) -> list[dict]:
  """``multi_process_run.py ARGS`` as ``processes`` processes of ``devices`` CPU devices -> their JSON lines."""
  env = {**os.environ, "JAX_PLATFORMS": "cpu",
         "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices} --xla_backend_optimization_level=0"}
  if processes > 1:
    env.update(DYNVLA_COORDINATOR=f"localhost:{_free_port()}", DYNVLA_NUM_PROCESSES=str(processes))
  procs = [subprocess.Popen([sys.executable, PROCESS, *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True,
                            env={**env, "DYNVLA_PROCESS_ID": str(i)} if processes > 1 else env)
           for i in range(processes)]
  outs = []
  for p in procs:
    try:
      outs.append(p.communicate(timeout=600)[0])
    except subprocess.TimeoutExpired:
      for q in procs:
        q.kill()
      pytest.fail(f"multi_process_run.py {args} timed out")
  for p, out in zip(procs, outs):
    assert p.returncode == 0, out[-4000:]
  return [json.loads([line for line in out.splitlines() if line.startswith('{"process"')][-1]) for out in outs]


def test_two_processes_write_a_checkpoint_that_one_process_resumes(tmp_path):
  """2 processes x 4 devices train 2 steps on (4, 2), each building only its half of every batch; one
  process with 8 devices resumes their checkpoint on (2, 4); all losses equal a one-device run's."""
  wd = str(tmp_path / "run")
  a, b = _run_processes([wd, "data=4,fsdp=2", "2"], devices=4, processes=2)
  assert (a["process"], b["process"], a["processes"], a["devices"]) == (0, 1, 2, 8)
  assert a["rows"] == [[0, 8]] and b["rows"] == [[8, 16]]  # each host built only its rows
  assert a["losses"] == b["losses"] and len(a["losses"]) == 2
  (c,) = _run_processes([wd, "data=2,fsdp=4", "4", "--reference"], devices=8, processes=1)
  assert c["start"] == 2 and c["rows"] == []  # one process owns every row: the plain batch
  np.testing.assert_allclose(a["losses"] + c["losses"], c["reference"], rtol=1e-5)
  assert [r["step"] for r in metrics.read(os.path.join(wd, metrics.METRICS_FILE))] == [1, 2, 3, 4]
