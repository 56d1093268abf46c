"""Data parallelism with jax.sharding: one 'data' mesh axis over every device of every host.

Params and optimiser state are replicated; batches are sharded along their batch axis. On one
machine nothing here starts a distributed runtime. For several hosts, call
`maybe_initialize_distributed()` first thing in the entry point (before any JAX computation);
it initialises only when asked by the environment:

- `JAX_COORDINATOR_ADDRESS` (host:port of process 0), `JAX_NUM_PROCESSES`, `JAX_PROCESS_ID`:
  explicit initialisation with those values (all three must be set), or
- `ONEPOSE_DISTRIBUTED=auto`: `jax.distributed.initialize()` with JAX's cluster auto-detection
  (SLURM, Open MPI, Kubernetes/GKE TPU, ...), or
- nothing set: single process, nothing initialised.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"
_EXPLICIT_VARS = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def maybe_initialize_distributed(env: Mapping[str, str] | None = None) -> bool:
    """Start jax.distributed when the environment asks for it; return whether it did.

    Raises ValueError when only some of the explicit variables are set (a half-configured
    launch would otherwise hang waiting for the coordinator).
    """
    env = os.environ if env is None else env
    present = [v for v in _EXPLICIT_VARS if env.get(v)]
    if present and len(present) != len(_EXPLICIT_VARS):
        missing = [v for v in _EXPLICIT_VARS if v not in present]
        raise ValueError(f"multi-host launch: {present} set but {missing} missing")
    if present:
        jax.distributed.initialize(
            coordinator_address=env["JAX_COORDINATOR_ADDRESS"],
            num_processes=int(env["JAX_NUM_PROCESSES"]),
            process_id=int(env["JAX_PROCESS_ID"]),
        )
        return True
    if env.get("ONEPOSE_DISTRIBUTED", "").lower() == "auto":
        jax.distributed.initialize()
        return True
    return False


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh named 'data' over `devices` (default: all devices of all processes)."""
    devs = list(jax.devices() if devices is None else devices)
    if not devs:
        raise ValueError("make_mesh: no devices")
    return Mesh(np.asarray(devs, dtype=object), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    """Sharding that keeps a full copy on every device (params, optimiser state, keys)."""
    return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh, *, batch_axis: int = 1) -> NamedSharding:
    """Shard axis `batch_axis` of every leaf over 'data' (train batches are [accum, B, ...])."""
    return NamedSharding(mesh, PartitionSpec(*([None] * batch_axis), DATA_AXIS))


def local_batch_slice(global_batch: int, mesh: Mesh) -> slice:
    """Which rows of the global micro-batch this process loads: those its devices hold.

    Read from the batch sharding itself, so it is right whatever the device order of the mesh;
    needs global_batch divisible by the number of devices and this process's rows contiguous.
    """
    n_dev = mesh.devices.size
    if global_batch % n_dev:
        raise ValueError(f"batch_size {global_batch} is not divisible by the {n_dev} data-parallel devices")
    spans = NamedSharding(mesh, PartitionSpec(DATA_AXIS)).addressable_devices_indices_map((global_batch,))
    rows = sorted({(idx[0].start or 0, global_batch if idx[0].stop is None else idx[0].stop) for idx in spans.values()})
    for (_, stop), (start, _) in zip(rows, rows[1:], strict=False):
        if start != stop:
            raise ValueError(f"this process's rows of the batch are not contiguous: {rows}")
    return slice(rows[0][0], rows[-1][1])


def put_batch(host_batch: Any, sharding: NamedSharding, *, global_batch: int, batch_axis: int = 1) -> Any:
    """Host (process-local) numpy batch -> global jax.Array batch sharded over 'data'.

    Each leaf holds this process's rows along `batch_axis`; the global shape has `global_batch`
    there. On one process this is a plain sharded device_put.
    """

    def put(x):
        x = np.asarray(x)
        shape = list(x.shape)
        shape[batch_axis] = global_batch
        return jax.make_array_from_process_local_data(sharding, x, tuple(shape))

    return jax.tree.map(put, host_batch)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Place every leaf of `tree` fully replicated on the mesh (every process passes the same values).

    Built from host copies with make_array_from_callback, which also works when the mesh spans
    devices of other processes (a plain device_put of a local array does not).
    """
    sharding = replicated(mesh)

    def put(x):
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(put, tree)
