"""Config machinery: overrides (dotted and leaf), type parsing, errors naming valid keys, presets, CLI."""

import dataclasses
import os
import subprocess
import sys

import pytest

from dynvla_jax.stages import tokenizer as stage
from dynvla_jax.train import config as config_lib


def test_override_dotted_and_leaf_keys_with_type_parsing():
  cfg = stage.get_config("tiny")
  new = config_lib.override(cfg, {"optim.peak_lr": "3e-4", "hidden": "48", "decouple": "false",
                                  "no_decay": "codebook,bias", "loop.steps": 7})
  assert new.optim.peak_lr == 3e-4 and new.model.hidden == 48 and new.model.decouple is False
  assert new.optim.no_decay == ("codebook", "bias") and new.loop.steps == 7
  assert config_lib.override(cfg, {"action_scale": "(1, 2, 3)"}).model.action_scale == (1.0, 2.0, 3.0)
  assert cfg.model.hidden == 64  # the original is untouched (frozen dataclasses)
  with pytest.raises(dataclasses.FrozenInstanceError):
    cfg.model.hidden = 1


def test_unknown_key_names_the_valid_ones():
  pattern = r"unknown config key 'hiden'.*did you mean.*valid keys: .*'model.hidden"
  with pytest.raises(ValueError, match=pattern):
    stage.get_config("tiny", hiden="3")


def test_ambiguous_leaf_and_bad_values():
  with pytest.raises(ValueError, match="ambiguous"):
    stage.get_config("tiny", batch_size="4")  # loop.batch_size and eval.batch_size
  assert stage.get_config("tiny", **{"eval.batch_size": "4"}).eval.batch_size == 4
  with pytest.raises(ValueError, match="expected a value of type int"):
    stage.get_config("tiny", hidden="wide")
  with pytest.raises(ValueError, match="OptimConfig.peak_lr"):
    stage.get_config("tiny", peak_lr="2.0")  # __post_init__ runs again on the new value
  with pytest.raises(ValueError, match="image_size, bev_size"):
    stage.get_config("tiny", world_preset="small")  # model sizes no longer match the world


def test_round_trip_through_json(tmp_path):
  cfg = stage.get_config("small", decouple="false", no_decay="codebook")
  config_lib.save(cfg, str(tmp_path))
  assert config_lib.load(stage.TokenizerStageConfig, str(tmp_path)) == cfg
  with pytest.raises(ValueError, match="unknown field"):
    config_lib.from_dict(config_lib.LoopConfig, {"stepz": 1})


def test_presets_registry():
  assert set(stage.PRESETS.names) >= {"tiny", "small", "base", "paper", "debug"}
  paper = stage.get_config("paper")
  m, o, lp = paper.model, paper.optim, paper.loop
  assert (m.hidden, m.enc_layers, m.dec_layers, lp.batch_size, lp.steps) == (1024, 12, 8, 32, 200_000)
  assert (o.peak_lr, o.warmup_steps, o.b1, o.b2) == (1e-4, 1000, 0.9, 0.95)
  weights = (paper.loss.mse, paper.loss.perceptual, paper.loss.bev, paper.loss.vq, paper.loss.act)
  assert weights == (1, 1, 0.1, 1, 1)
  with pytest.raises(ValueError, match="did you mean"):
    stage.PRESETS.get("smal")
  with pytest.raises(ValueError, match="registered twice"):
    stage.PRESETS.register("tiny", stage._tiny)


def test_parse_cli():
  args = config_lib.parse_cli(["--preset", "tiny", "--workdir", "/tmp/x", "--steps", "9", "--seed", "3",
                               "peak_lr=5e-4", "model.decouple=0"], stage.PRESETS)
  assert args.workdir == "/tmp/x" and args.preset == "tiny" and not args.overwrite
  c = args.config
  assert (c.loop.steps, c.loop.seed, c.optim.peak_lr, c.model.decouple) == (9, 3, 5e-4, False)
  with pytest.raises(ValueError, match="valid keys"):
    config_lib.parse_cli(["--workdir", "/tmp/x", "nope=1"], stage.PRESETS)
  with pytest.raises(ValueError, match="key=value"):
    config_lib.parse_cli(["--workdir", "/tmp/x", "nope"], stage.PRESETS)


_CPU_DEVICES_CHILD = """
import experiments.closed_loop, experiments.ego_mlp, experiments.evaluate, experiments.pipeline
import experiments.rft, experiments.sft, experiments.tokenizer, experiments.world
from dynvla_jax.stages import sft
from dynvla_jax.train import config as config_lib, sharding
import jax

args = config_lib.parse_cli(["--preset", "tiny", "--workdir", "W", "--cpu-devices", "2"], sft.PRESETS)
print("mesh", dict(args.mesh.shape), jax.device_count())
try:
  sharding.set_cpu_devices(4)
except RuntimeError as e:
  print("late:", e)
"""


def test_cpu_devices_splits_the_cpu_and_no_import_starts_the_backend_first():
  """--cpu-devices only works if nothing made a jax array before the command line is read: importing
  every experiment (world, renderer, scorer, models) must leave the backend unstarted. Once it has
  started, the count is fixed and the error says so."""
  env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
  root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  out = subprocess.run([sys.executable, "-c", _CPU_DEVICES_CHILD], cwd=root, env={**env, "JAX_PLATFORMS": "cpu"},
                       capture_output=True, text=True, timeout=300)
  assert out.returncode == 0, out.stderr[-3000:]
  assert "mesh {'data': 2, 'fsdp': 1} 2" in out.stdout
  assert "late: --cpu-devices 4: the XLA backend of this process has already started" in out.stdout
  assert "XLA_FLAGS=--xla_force_host_platform_device_count=4" in out.stdout
  with pytest.raises(ValueError, match=r"--cpu-devices: expected an int >= 1, got 0"):
    config_lib.parse_cli(["--workdir", "/tmp/x", "--cpu-devices", "0"], stage.PRESETS)
