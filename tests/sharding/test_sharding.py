"""The sharding module on one device: mesh specs, the rule table, batch checks, multi-host settings."""

import jax
import numpy as np
import pytest
from jax.sharding import AxisType, PartitionSpec as P

from dynvla_jax.train import sharding


def test_mesh_specs_resolve_to_axis_sizes():
  assert sharding.parse_mesh_spec("data=4,fsdp=2") == {"data": 4, "fsdp": 2}
  assert sharding.parse_mesh_spec(None) == {} and sharding.parse_mesh_spec(" ") == {}
  assert sharding.mesh_shape(None, 8) == (8, 1)  # default: every device on data
  assert sharding.mesh_shape("fsdp=2", 8) == (4, 2)  # data takes what the other axes leave
  assert sharding.mesh_shape("data=2,fsdp=-1", 8) == (2, 4)
  assert sharding.mesh_shape({"data": 8}, 8) == (8, 1)
  assert sharding.mesh_shape("fsdp=8", 8) == (1, 8)


@pytest.mark.parametrize("spec, match", [
    ("data=4,model=2", "unknown axis 'model'; expected axes \\('data', 'fsdp'\\)"),
    ("data4", "expected comma-separated axis=size"),
    ("data=4,data=2", "axis 'data' is given twice"),
    ("data=x", "expected an integer size for axis 'data'"),
    ("fsdp=0", "expected an int >= 1 or -1"),
    ("data=-1,fsdp=-1", "at most one axis may be -1"),
    ("data=4,fsdp=4", "multiply to 16, expected the device count 8"),
    ("fsdp=3", "do not divide|does not divide the device count 8"),
])
def test_bad_mesh_specs_name_the_problem(spec, match):
  with pytest.raises(ValueError, match=match):
    sharding.mesh_shape(spec, 8)


def test_make_mesh_uses_auto_axes_on_the_devices():
  mesh = sharding.make_mesh()
  assert mesh.axis_names == sharding.MESH_AXES and mesh.size == jax.device_count()
  assert all(t == AxisType.Auto for t in mesh.axis_types)
  assert sharding.describe(mesh) == f"data={jax.device_count()},fsdp=1"
  with pytest.raises(ValueError, match="expected the device count"):
    sharding.make_mesh(f"data={jax.device_count() + 1}")


def test_rule_table():
  spec = sharding.param_spec
  # FSDP: the largest dim that the fsdp size divides (the first on a tie), if the array is large enough.
  assert spec("params/encoder/mlp/fc1/kernel", (64, 128), 2) == P(None, "fsdp")
  assert spec("params/head/kernel", (64, 300), 4) == P(None, "fsdp")
  assert spec("params/head/kernel", (64, 300), 8) == P("fsdp")  # 300 % 8 != 0: the next dim
  assert spec("params/w", (64, 64), 2) == P("fsdp")
  assert spec("params/qkv/kernel", (64, 3, 2, 32), 2) == P("fsdp")
  assert spec("params/w", (4099, 3), 2) == P()  # no dim divisible by 2
  assert spec("params/w", (32, 32), 2) == P()  # 1024 elements < MIN_FSDP_SIZE
  assert spec("params/w", (32, 32), 2, min_size=1) == P("fsdp")
  assert spec("params/w", (64, 128), 1) == P()  # no fsdp axis: replicated
  # Replicated by rule: codebooks, biases, norm scales.
  assert spec("params/vq_ego/codebook", (4096, 64), 2) == P()
  assert spec("params/big/bias", (8192,), 2) == P() and spec("params/ln/scale", (8192,), 2) == P()
  # Adam moments and the RFT reference follow their parameter (same shape, same path tail).
  assert spec("opt_state/1/0/mu/encoder/mlp/fc1/kernel", (64, 128), 2) == P(None, "fsdp")
  assert spec("extra/ref/head/kernel", (64, 300), 4) == P(None, "fsdp")
  assert spec("opt_state/1/0/count", (), 2) == P()
  with pytest.raises(ValueError, match="expected 'replicate' or 'fsdp'"):
    spec("params/w", (64, 128), 2, rules=((".*", "tensor"),))


def test_state_shardings_and_batches_on_one_device():
  mesh = sharding.make_mesh(devices=jax.devices()[:1])
  tree = {"params": {"w": jax.ShapeDtypeStruct((64, 128), np.float32)}, "step": jax.ShapeDtypeStruct((), np.int32)}
  shardings = sharding.state_shardings(tree, mesh)
  assert sharding.spec_table(shardings) == {"params/w": str(P()), "step": str(P())}
  assert sharding.process_rows(mesh, 6) == slice(0, 6)
  batch = sharding.shard_batch({"x": np.arange(6.0), "scale": np.float32(2.0)}, mesh)
  np.testing.assert_array_equal(np.asarray(batch["x"]), np.arange(6.0))
  assert batch["scale"].shape == () and float(batch["scale"]) == 2.0
  assert sharding.activation_constraint(batch["x"], None) is batch["x"]


def test_batch_size_must_divide_over_the_data_parallel_axes():
  mesh = sharding.make_mesh(devices=jax.devices()[:1])
  sharding.check_batch_size(7, mesh)  # one device divides anything

  class FakeMesh:  # check_batch_size only reads the axis sizes
    shape = {"data": 4, "fsdp": 2}

  with pytest.raises(ValueError, match=r"loop.batch_size: expected a multiple of the data-parallel size 8 "
                                       r"\(mesh data=4,fsdp=2.*got 12"):
    sharding.check_batch_size(12, FakeMesh())


def test_distributed_settings_from_the_environment():
  assert sharding.distributed_settings({}) is None
  assert sharding.distributed_settings({"DYNVLA_DISTRIBUTED": "auto"}) == {}
  env = {"DYNVLA_COORDINATOR": "10.0.0.1:1234", "DYNVLA_NUM_PROCESSES": "2", "DYNVLA_PROCESS_ID": "1",
         "DYNVLA_LOCAL_DEVICE_IDS": "0,1"}
  assert sharding.distributed_settings(env) == {"coordinator_address": "10.0.0.1:1234", "num_processes": 2,
                                                "process_id": 1, "local_device_ids": [0, 1]}
  jax_env = {"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "0"}
  assert sharding.distributed_settings(jax_env)["num_processes"] == 4
  with pytest.raises(ValueError, match="DYNVLA_COORDINATOR is set: expected DYNVLA_NUM_PROCESSES"):
    sharding.distributed_settings({"DYNVLA_COORDINATOR": "h:1"})
  with pytest.raises(ValueError, match="DYNVLA_PROCESS_ID: expected an integer"):
    sharding.distributed_settings({**env, "DYNVLA_PROCESS_ID": "one"})
  with pytest.raises(ValueError, match="expected 0 <= id < num_processes 2"):
    sharding.distributed_settings({**env, "DYNVLA_PROCESS_ID": "2"})
  with pytest.raises(ValueError, match="DYNVLA_DISTRIBUTED: expected 'auto'"):
    sharding.distributed_settings({"DYNVLA_DISTRIBUTED": "maybe"})
  assert sharding.initialize_distributed({}) is False  # one process: nothing to do
