"""Device mesh and shardings: the one place that decides where arrays live (openpi ``training/sharding.py``).

Everything runs on one device for now: the mesh is 1 x 1 and every sharding is replicated. The stages
only ever ask this module for shardings (``state_shardings`` for the train state, ``batch_sharding``
for inputs, ``replicated`` for metrics), so adding data or FSDP parallelism later is a change here:
make ``make_mesh`` span the devices and give ``state_shardings`` per-parameter rules.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA_AXIS = "data"  # batch dimension
FSDP_AXIS = "fsdp"  # parameter sharding (unused for now: size 1)


def make_mesh(num_devices: int = 1) -> Mesh:
  """A (data, fsdp) mesh over the first ``num_devices`` local devices (data-parallel only)."""
  devices = jax.devices()[:num_devices]
  if len(devices) < num_devices:
    raise ValueError(f"make_mesh: expected at least {num_devices} devices, got {len(jax.devices())}")
  return Mesh(np.asarray(devices).reshape(num_devices, 1), (DATA_AXIS, FSDP_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def batch_sharding(mesh: Mesh) -> NamedSharding:
  """Leading (batch) axis over the data axis, the rest replicated."""
  return NamedSharding(mesh, P(DATA_AXIS))


def state_shardings(abstract_state: Any, mesh: Mesh) -> Any:
  """Shardings for a train-state pytree of ShapeDtypeStructs; the hook for FSDP rules (replicated now)."""
  return jax.tree.map(lambda _: replicated(mesh), abstract_state)


def shard_batch(batch: Any, mesh: Mesh) -> Any:
  """Host batch (numpy pytree) -> device arrays sharded along the batch axis (scalars replicated)."""
  return jax.tree.map(
      lambda x: jax.device_put(x, batch_sharding(mesh) if np.ndim(x) else replicated(mesh)), batch)


def activation_constraint(x: jax.Array, mesh: Mesh | None, spec: P = P(DATA_AXIS)) -> jax.Array:
  """Pin an activation's sharding inside jit (a no-op without a mesh)."""
  if mesh is None:
    return x
  return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))
