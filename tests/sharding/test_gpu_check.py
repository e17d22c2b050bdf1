"""experiments.gpu_check: one line and exit 0 without an accelerator; the forced CPU path writes its JSON."""

import json

import pytest

from experiments import gpu_check


def test_without_an_accelerator_it_says_so_and_exits_0(tmp_path, capsys):
  out = tmp_path / "check.json"
  assert gpu_check.main(["--out", str(out)]) == 0
  printed = capsys.readouterr().out.strip().splitlines()
  assert len(printed) == 1 and "no accelerator" in printed[0]
  assert not out.exists()


def test_forced_cpu_run_writes_the_report(tmp_path):
  out = tmp_path / "check.json"
  assert gpu_check.main(["--out", str(out), "--force-cpu", "--stages", "sft", "--steps", "1", "--warmup", "0"]) == 0
  report = json.loads(out.read_text())
  assert report["backend"] == "cpu" and report["dtype"] == "bfloat16" and set(report["stages"]) == {"sft"}
  r = report["stages"]["sft"]
  assert r["preset"] == "tiny" and r["step_seconds"] > 0 and r["samples_per_sec"] > 0 and r["tokens_per_sec"] > 0
  assert r["flops_per_step_analytic"] > 0 and r["flops_per_step_xla"] > 0
  assert r["mfu"] is None  # no peak FLOP/s for a CPU
  assert r["memory"]["argument_size_in_bytes"] > 0


def test_peak_table_and_bad_arguments():
  assert gpu_check.peak_flops("NVIDIA H100 80GB HBM3") == 989e12
  assert gpu_check.peak_flops("NVIDIA H100 PCIe") == 756e12
  assert gpu_check.peak_flops("NVIDIA H200") == 989e12 and gpu_check.peak_flops("NVIDIA A100-SXM4-80GB") == 312e12
  assert gpu_check.peak_flops("cpu") is None
  with pytest.raises(ValueError, match="--stages: expected a comma-separated subset"):
    gpu_check.main(["--out", "/tmp/unused.json", "--stages", "vla"])
