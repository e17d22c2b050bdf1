"""Device mesh, sharding rules and multi-host set-up: the one place that decides where arrays live.

Pattern: openpi ``training/sharding.py`` and big_vision ``sharding.py``: a named device mesh, one rule
table for the train state, the batch split over the data-parallel axes, ``jax.jit`` with
``NamedSharding``s at its boundary and XLA's partitioner (GSPMD / Shardy) for everything inside.

**Mesh** (``make_mesh``, the ``--mesh`` flag of every experiment). Two named axes:

* ``data``: pure data parallelism. The batch is split over it, the train state is replicated along it.
* ``fsdp``: fully sharded data parallelism (ZeRO-3). The batch is split over it too (an FSDP group is
  data-parallel), and parameters, optimizer moments and the RFT reference params are split along it
  by ``PARAM_RULES``; XLA all-gathers a weight where a layer needs it whole and reduce-scatters its
  gradient.

``--mesh data=4,fsdp=2`` spans 8 devices; an omitted ``data`` (or ``data=-1``) takes the devices the
other axes leave, so the default (no flag) puts every device on ``data``. The product must equal the
device count of the run (all hosts together). There is no tensor-parallel axis: the models here are
at most ~100M parameters at ``base``, whose activations and weights fit one accelerator, so splitting
single matmuls would only add communication; FSDP already divides the state's memory.

**Axis types.** The mesh is built with ``AxisType.Auto`` on purpose (``jax.make_mesh`` defaults to
``Explicit`` in this JAX). With Explicit axes the sharding becomes part of every array's type and each
op whose output sharding is ambiguous (e.g. a matmul contracting an FSDP-sharded weight dimension, a
reshape merging a sharded dim) must be told its ``out_sharding``: every Flax module would have to
become sharding-aware. With Auto axes the models stay sharding-agnostic: shardings are fixed at the
jit boundary (train state by the rule table, batch over the data-parallel axes, metrics replicated)
and the partitioner propagates them inside. A computation's values do not depend on the sharding
(random bits included: ``jax_threefry_partitionable``), only its summation order, which is why the
tests compare meshes within 1e-5 rather than bit for bit.

**Rule table** (``PARAM_RULES``): (regex, rule) pairs matched against the "/"-joined path of each
train-state leaf (``params/...``, ``opt_state/.../mu/...``, ``extra/ref/...``); the first match wins.
``FSDP`` splits the largest dimension that the ``fsdp`` axis size divides (the first one on a tie),
and only for arrays of at least ``MIN_FSDP_SIZE`` elements; anything smaller, any leaf without such a
dimension and any ``REPLICATE`` match is replicated. Optimizer moments have their parameter's shape,
so they always get their parameter's sharding.

**Several hosts.** ``initialize_distributed`` calls ``jax.distributed.initialize`` from environment
variables (below) before any device is touched (``config.parse_cli`` does this for every
experiment); then ``jax.devices()`` lists every host's devices and the mesh spans them. Each process
builds only its rows of a batch (``process_rows``; ``loop.Task.local_batch``) and ``shard_batch``
assembles the global array from the per-process parts (``jax.make_array_from_process_local_data``).
Orbax writes and reads checkpoints sharded (each process its shards) and restores them onto
whatever shardings the abstract state carries, so a run saved on one mesh resumes on another.

Environment (first match wins)::

    DYNVLA_COORDINATOR=host:port   (or JAX_COORDINATOR_ADDRESS)  process 0's address, same on all hosts
    DYNVLA_NUM_PROCESSES=N         (or JAX_NUM_PROCESSES)        number of processes
    DYNVLA_PROCESS_ID=i            (or JAX_PROCESS_ID)           0 .. N - 1, one per process
    DYNVLA_LOCAL_DEVICE_IDS=0,1    (optional)                    the devices this process drives
    DYNVLA_DISTRIBUTED=auto        instead of the above: let JAX detect SLURM / Open MPI / TPU
"""

from __future__ import annotations

import os
import re
from typing import Any, Mapping, Sequence

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec as P

from dynvla_jax.train import optimizer

DATA_AXIS = "data"  # pure data parallelism: batch split, state replicated
FSDP_AXIS = "fsdp"  # fully sharded data parallelism: batch split, state split by PARAM_RULES
MESH_AXES: tuple[str, ...] = (DATA_AXIS, FSDP_AXIS)
BATCH_AXES: tuple[str, ...] = (DATA_AXIS, FSDP_AXIS)  # the batch's leading dim is split over both

REPLICATE = "replicate"
FSDP = "fsdp"
# Below this many elements (16 KiB in fp32) an array is replicated: all-gathering it would cost more
# latency than the memory it saves (biases, norms, the tiny presets' smallest kernels).
MIN_FSDP_SIZE = 4096

# The train state's sharding, by the "/"-joined leaf path (first match wins; see the module docstring).
PARAM_RULES: tuple[tuple[str, str], ...] = (
    (r"codebook", REPLICATE),  # VQ codebooks: every lookup compares against all codes; small
    (r"(^|/)(bias|scale)$", REPLICATE),  # biases and norm scales: 1-D and small
    (r".*", FSDP),  # everything else: weights, embeddings, their Adam moments, the RFT reference
)


# Mesh -----------------------------------------------------------------------------------------------
def parse_mesh_spec(spec: str | Mapping[str, int] | None) -> dict[str, int]:
  """``"data=4,fsdp=2"`` (or a mapping) -> {axis: size}; -1 means "the remaining devices".

  Raises ValueError naming the bad item: an unknown axis, a repeated one, a size that is not a
  positive int (or -1), or more than one -1.
  """
  if spec is None or (isinstance(spec, str) and not spec.strip()):
    return {}
  if isinstance(spec, str):
    items = {}
    for part in spec.split(","):
      name, eq, size = part.partition("=")
      name = name.strip()
      if not eq or not name:
        raise ValueError(f"--mesh {spec!r}: expected comma-separated axis=size items (e.g. data=4,fsdp=2), "
                         f"got {part!r}")
      if name in items:
        raise ValueError(f"--mesh {spec!r}: axis {name!r} is given twice")
      try:
        items[name] = int(size)
      except ValueError:
        raise ValueError(f"--mesh {spec!r}: expected an integer size for axis {name!r}, got {size!r}") from None
  else:
    items = dict(spec)
  for name, size in items.items():
    if name not in MESH_AXES:
      raise ValueError(f"--mesh: unknown axis {name!r}; expected axes {MESH_AXES}")
    if not isinstance(size, (int, np.integer)) or (size < 1 and size != -1):
      raise ValueError(f"--mesh: axis {name!r} size: expected an int >= 1 or -1 (the rest), got {size!r}")
  if sum(1 for v in items.values() if v == -1) > 1:
    raise ValueError(f"--mesh {spec!r}: at most one axis may be -1")
  return {k: int(v) for k, v in items.items()}


def mesh_shape(spec: str | Mapping[str, int] | None, num_devices: int) -> tuple[int, ...]:
  """Axis sizes in ``MESH_AXES`` order for ``num_devices`` devices.

  An omitted ``data`` axis behaves as ``data=-1``; other omitted axes are 1. Raises ValueError when the
  sizes cannot multiply to ``num_devices``.
  """
  sizes = parse_mesh_spec(spec)
  sizes.setdefault(DATA_AXIS, -1 if -1 not in sizes.values() else 1)
  fixed = int(np.prod([v for v in sizes.values() if v != -1]))
  rest = [k for k, v in sizes.items() if v == -1]
  if rest:
    if num_devices % fixed:
      raise ValueError(f"--mesh {_spec_str(spec)}: the fixed axis sizes multiply to {fixed}, which does not "
                       f"divide the device count {num_devices}")
    sizes[rest[0]] = num_devices // fixed
  shape = tuple(sizes.get(a, 1) for a in MESH_AXES)
  if int(np.prod(shape)) != num_devices:
    raise ValueError(f"--mesh {_spec_str(spec)}: the axis sizes {dict(zip(MESH_AXES, shape))} multiply to "
                     f"{int(np.prod(shape))}, expected the device count {num_devices}")
  return shape


def _spec_str(spec: Any) -> str:
  return repr(spec) if spec is not None else "(default)"


def make_mesh(spec: str | Mapping[str, int] | None = None, *, devices: Sequence[Any] | None = None) -> Mesh:
  """A (data, fsdp) mesh with Auto axis types over ``devices`` (default: every device of every host).

  Args:
    spec: ``"data=4,fsdp=2"``, a mapping, or None (all devices on ``data``); see ``mesh_shape``.
    devices: the devices to span (e.g. ``jax.devices()[:1]`` for a one-device reference run).
  """
  devices = list(jax.devices() if devices is None else devices)
  shape = mesh_shape(spec, len(devices))
  # jax.make_mesh orders the devices for the topology (hosts contiguous, so that each process's batch
  # rows form one block); Auto axis types: see the module docstring.
  return jax.make_mesh(shape, MESH_AXES, axis_types=(AxisType.Auto,) * len(MESH_AXES), devices=devices)


def describe(mesh: Mesh) -> str:
  """``"data=4,fsdp=2"``: the spec that rebuilds ``mesh``'s shape."""
  return ",".join(f"{a}={mesh.shape[a]}" for a in MESH_AXES)


def data_parallel_size(mesh: Mesh) -> int:
  """How many ways the batch is split (data x fsdp)."""
  return int(np.prod([mesh.shape[a] for a in BATCH_AXES]))


def check_batch_size(batch_size: int, mesh: Mesh, what: str = "loop.batch_size") -> None:
  """ValueError unless the data-parallel size divides ``batch_size``."""
  dp = data_parallel_size(mesh)
  if batch_size % dp:
    raise ValueError(f"{what}: expected a multiple of the data-parallel size {dp} (mesh {describe(mesh)}: "
                     f"the batch is split over {' x '.join(BATCH_AXES)}), got {batch_size}")


# Shardings ------------------------------------------------------------------------------------------
def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def batch_spec() -> P:
  """Leading (batch) dim over the data-parallel axes, the rest replicated."""
  return P(BATCH_AXES)


def batch_sharding(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, batch_spec())


def param_spec(path: str, shape: Sequence[int], fsdp_size: int,
               rules: Sequence[tuple[str, str]] = PARAM_RULES, min_size: int = MIN_FSDP_SIZE) -> P:
  """The PartitionSpec of one train-state leaf by the first matching rule (see the module docstring).

  Args:
    path: the leaf's "/"-joined key path, e.g. ``params/encoder/block0/mlp/fc1/kernel``.
    shape: its shape.
    fsdp_size: the size of the mesh's ``fsdp`` axis.
    rules: (regex, REPLICATE | FSDP) pairs, first match wins (no match: replicated).
    min_size: arrays with fewer elements are replicated.
  """
  rule = next((r for pattern, r in rules if re.search(pattern, path)), REPLICATE)
  if rule not in (REPLICATE, FSDP):
    raise ValueError(f"sharding rule for {path!r}: expected {REPLICATE!r} or {FSDP!r}, got {rule!r}")
  n = fsdp_size
  if rule == REPLICATE or n == 1 or int(np.prod(shape)) < min_size:
    return P()
  for dim in sorted(range(len(shape)), key=lambda d: -shape[d]):  # stable: the first dim on a tie
    if shape[dim] % n == 0:
      return P(*([None] * dim + [FSDP_AXIS]))
  return P()


def state_shardings(abstract_state: Any, mesh: Mesh, rules: Sequence[tuple[str, str]] = PARAM_RULES,
                    min_size: int = MIN_FSDP_SIZE) -> Any:
  """NamedShardings for a train-state pytree of ShapeDtypeStructs by ``rules``."""
  return jax.tree_util.tree_map_with_path(
      lambda p, x: NamedSharding(mesh, param_spec(optimizer.path_str(p), np.shape(x), mesh.shape[FSDP_AXIS],
                                                  rules, min_size)),
      abstract_state)


def spec_table(shardings: Any) -> dict[str, str]:
  """{leaf path: PartitionSpec as text} of a sharding pytree (what the rule table decided, for logs)."""
  return {optimizer.path_str(p): str(s.spec) for p, s in jax.tree_util.tree_leaves_with_path(shardings)}


# Host data -> global arrays -------------------------------------------------------------------------
def process_rows(mesh: Mesh, batch_size: int) -> slice:
  """The rows of a global batch of ``batch_size`` whose shards live on this process's devices.

  One process: ``slice(0, batch_size)``. Several: the block this host builds and hands to
  ``shard_batch``. Raises ValueError for a batch the data-parallel size does not divide, or a mesh
  whose local devices do not hold one contiguous block of rows.
  """
  check_batch_size(batch_size, mesh)
  idx = batch_sharding(mesh).addressable_devices_indices_map((batch_size,))
  starts = sorted({(s[0].start or 0, s[0].stop if s[0].stop is not None else batch_size) for s in idx.values()})
  lo, hi = starts[0][0], starts[-1][1]
  if sum(b - a for a, b in starts) != hi - lo:
    raise ValueError(f"mesh {describe(mesh)}: process {jax.process_index()}'s devices hold batch rows "
                     f"{starts}, expected one contiguous block (build the mesh with sharding.make_mesh)")
  return slice(lo, hi)


def shard_batch(batch: Any, mesh: Mesh, batch_size: int | None = None) -> Any:
  """This process's rows of a batch (numpy pytree) -> global device arrays split along the batch axis.

  Args:
    batch: host arrays whose leading dim holds ``process_rows(mesh, batch_size)`` of the global batch
      (all of it with one process); 0-d leaves are replicated.
    mesh: the mesh.
    batch_size: the global batch size (default: the local leading dim, one process only).
  """
  sharding = batch_sharding(mesh)

  def put(x):
    x = np.asarray(x)
    if x.ndim == 0:
      return _put_replicated(x, mesh)
    size = batch_size if batch_size is not None else x.shape[0] * jax.process_count()
    check_batch_size(size, mesh, what="batch size")
    return jax.make_array_from_process_local_data(sharding, x, (size,) + x.shape[1:])

  return jax.tree.map(put, batch)


def _put_replicated(x: np.ndarray, mesh: Mesh) -> jax.Array:
  return jax.make_array_from_callback(x.shape, replicated(mesh), lambda idx: x[idx])


def put_replicated(tree: Any, mesh: Mesh) -> Any:
  """Host values that every process holds alike (e.g. an earlier stage's params) -> replicated arrays."""
  return jax.tree.map(lambda x: _put_replicated(np.asarray(x), mesh), tree)


def activation_constraint(x: jax.Array, mesh: Mesh | None, spec: P | None = None) -> jax.Array:
  """Pin an activation's sharding inside jit (default: batch over the data-parallel axes); no-op without a mesh."""
  if mesh is None:
    return x
  return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, batch_spec() if spec is None else spec))


def constrain_batch(tree: Any, mesh: Mesh | None) -> Any:
  """``activation_constraint`` on every leaf of ``tree`` whose leading dim is a batch dim."""
  if mesh is None:
    return tree
  return jax.tree.map(lambda x: activation_constraint(x, mesh) if np.ndim(x) else x, tree)


# Several hosts --------------------------------------------------------------------------------------
ENV_COORDINATOR = ("DYNVLA_COORDINATOR", "JAX_COORDINATOR_ADDRESS")
ENV_NUM_PROCESSES = ("DYNVLA_NUM_PROCESSES", "JAX_NUM_PROCESSES")
ENV_PROCESS_ID = ("DYNVLA_PROCESS_ID", "JAX_PROCESS_ID")
ENV_LOCAL_DEVICE_IDS = ("DYNVLA_LOCAL_DEVICE_IDS",)
ENV_AUTO = "DYNVLA_DISTRIBUTED"


def _first(environ: Mapping[str, str], names: Sequence[str]) -> tuple[str, str] | None:
  for n in names:
    if environ.get(n, "").strip():
      return n, environ[n].strip()
  return None


def distributed_settings(environ: Mapping[str, str] | None = None) -> dict[str, Any] | None:
  """``jax.distributed.initialize`` keyword arguments from the environment, or None for one process.

  Raises ValueError naming the missing or malformed variable.
  """
  env = os.environ if environ is None else environ
  coord = _first(env, ENV_COORDINATOR)
  if coord is None:
    auto = env.get(ENV_AUTO, "").strip().lower()
    if auto in ("", "0", "off", "false", "no"):
      return None
    if auto not in ("1", "auto", "on", "true", "yes"):
      raise ValueError(f"{ENV_AUTO}: expected 'auto' (or unset), got {env[ENV_AUTO]!r}")
    return {}  # SLURM / Open MPI / TPU: JAX fills in everything
  out: dict[str, Any] = {"coordinator_address": coord[1]}
  for key, names in (("num_processes", ENV_NUM_PROCESSES), ("process_id", ENV_PROCESS_ID)):
    found = _first(env, names)
    if found is None:
      raise ValueError(f"{coord[0]} is set: expected {' or '.join(names)} too")
    try:
      out[key] = int(found[1])
    except ValueError:
      raise ValueError(f"{found[0]}: expected an integer, got {found[1]!r}") from None
  if not 0 <= out["process_id"] < out["num_processes"] or out["num_processes"] < 1:
    raise ValueError(f"process id {out['process_id']}: expected 0 <= id < num_processes "
                     f"{out['num_processes']}")
  ids = _first(env, ENV_LOCAL_DEVICE_IDS)
  if ids is not None:
    try:
      out["local_device_ids"] = [int(i) for i in ids[1].split(",")]
    except ValueError:
      raise ValueError(f"{ids[0]}: expected comma-separated device ids, got {ids[1]!r}") from None
  return out


def set_cpu_devices(n: int) -> None:
  """Split this host's CPU into ``n`` XLA devices (``jax_num_cpu_devices``; the ``--cpu-devices`` flag).

  The default mesh then puts them all on ``data``: each device runs its share of a batch on its own
  thread, which on a small CPU host keeps the cores busier than one device's intra-op threads (the
  `small` Dynamics-CoT SFT step: 244-315 ms with 2 devices against 272-334 ms with one, 6-16% less in
  each of five alternating pairs on the 2-core machine). Accelerator platforms are unaffected. Call
  before anything touches a device.
  """
  if isinstance(n, bool) or not isinstance(n, int) or n < 1:
    raise ValueError(f"--cpu-devices: expected an int >= 1, got {n!r}")
  try:
    jax.config.update("jax_num_cpu_devices", n)
  except RuntimeError as e:  # JAX refuses once a backend has started
    raise RuntimeError(f"--cpu-devices {n}: the XLA backend of this process has already started (something "
                       f"made a jax array before the command line was read), so its CPU device count is "
                       f"fixed; set XLA_FLAGS=--xla_force_host_platform_device_count={n} in the "
                       f"environment instead") from e


def initialize_distributed(environ: Mapping[str, str] | None = None) -> bool:
  """``jax.distributed.initialize`` when the environment asks for several processes; True if it did.

  Call before anything touches a device. A second call (or one after JAX was initialised) is a no-op.
  """
  settings = distributed_settings(environ)
  if settings is None or jax.distributed.is_initialized():
    return False
  jax.distributed.initialize(**settings)
  return True


def barrier(name: str) -> None:
  """Wait until every process gets here (a no-op with one process)."""
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils

    multihost_utils.sync_global_devices(name)


def is_main_process() -> bool:
  """Process 0 writes the files every process would write alike (config, metrics, summaries)."""
  return jax.process_index() == 0
