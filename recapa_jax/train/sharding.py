"""Data parallelism through ``jax.sharding``: a 1-D ``data`` mesh over every device
(of every process), the global batch split along its leading axis, everything else
replicated. Multi-host through ``jax.distributed``.

Multi-host recipe: call :func:`initialize_distributed` first (before any other JAX
call), then build the mesh over ``jax.devices()`` (global). Every process holds the whole
(small) demonstration set, replicated with :func:`replicate`; batches sampled on device
from it are identical whatever the number of processes. A host-side input pipeline
instead gives each process its rows of the global batch and assembles them with
:func:`host_local_to_global` (``jax.make_array_from_process_local_data``).
"""

from __future__ import annotations

import itertools
import os

import jax
import numpy as np
from jax._src import distributed  # private: barrier() says why
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"
_BARRIER_CALLS = itertools.count()


def initialize_distributed(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> bool:
    """Start ``jax.distributed`` from arguments or the environment.

    Environment: ``RECAPA_COORDINATOR`` (host:port), ``RECAPA_NUM_PROCESSES``,
    ``RECAPA_PROCESS_ID``; without them, a SLURM job step of several tasks
    (``SLURM_NTASKS`` > 1: JAX reads SLURM's variables). With neither, and no arguments,
    this is a single-process run and nothing happens. Returns whether it initialised.
    On CPU the cross-process collectives use gloo.
    """
    coordinator_address = coordinator_address or os.environ.get("RECAPA_COORDINATOR")
    if num_processes is None and "RECAPA_NUM_PROCESSES" in os.environ:
        num_processes = int(os.environ["RECAPA_NUM_PROCESSES"])
    if process_id is None and "RECAPA_PROCESS_ID" in os.environ:
        process_id = int(os.environ["RECAPA_PROCESS_ID"])
    slurm = int(os.environ.get("SLURM_NTASKS", "1")) > 1
    if coordinator_address is None and num_processes is None and not slurm:
        return False
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU backend only
    if coordinator_address is None and num_processes is None:
        jax.distributed.initialize()  # SLURM's variables
        return True
    if coordinator_address is None or num_processes is None or process_id is None:
        raise ValueError(
            "multi-process run needs coordinator_address, num_processes and process_id "
            f"(got {coordinator_address!r}, {num_processes!r}, {process_id!r})"
        )
    jax.distributed.initialize(
        coordinator_address=coordinator_address, num_processes=num_processes, process_id=process_id
    )
    return True


def barrier(name: str, timeout_s: float = 1800.0) -> None:
    """Wait until every process reaches ``name`` (no-op with one process).

    Uses the coordination service's barrier: JAX has no public one, and a barrier built
    from a collective (``multihost_utils.sync_global_devices``) would itself be subject to
    the gloo context's 30 s start-up timeout that this call exists to avoid (processes
    that finish compiling at different times).
    """
    if jax.process_count() == 1:
        return
    client = distributed.global_state.client
    if client is None:
        raise RuntimeError("barrier() needs jax.distributed to be initialised")
    # every process calls the same barriers in the same order: the count makes names unique
    client.wait_at_barrier(f"{name}_{next(_BARRIER_CALLS)}", int(timeout_s * 1000))


def make_mesh(devices=None) -> Mesh:
    """A 1-D mesh with axis ``data`` over ``devices`` (default: all global devices)."""
    devs = np.asarray(jax.devices() if devices is None else devices)
    return Mesh(devs.reshape(-1), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def data_sharded(mesh: Mesh) -> NamedSharding:
    """Leading axis split over ``data`` (a prefix for a whole batch pytree)."""
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def check_divisible(batch_size: int, mesh: Mesh) -> None:
    n = mesh.devices.size
    if batch_size % n:
        raise ValueError(
            f"global batch size {batch_size} is not divisible by the {n} devices of the "
            f"'{DATA_AXIS}' mesh axis"
        )


def replicate(tree, mesh: Mesh):
    """Host values (identical on every process) -> replicated global arrays."""
    sharding = replicated(mesh)

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree.map(put, tree)


def process_rows(global_batch_size: int) -> slice:
    """This process's rows of a global batch (processes own contiguous equal blocks)."""
    n = jax.process_count()
    if global_batch_size % n:
        raise ValueError(f"global batch {global_batch_size} not divisible by {n} processes")
    per = global_batch_size // n
    i = jax.process_index()
    return slice(i * per, (i + 1) * per)


def host_local_to_global(local_batch, mesh: Mesh, global_batch_size: int):
    """Per-process rows [B / num_processes, ...] -> global arrays [B, ...] sharded on data."""
    sharding = data_sharded(mesh)

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_process_local_data(
            sharding, x, (global_batch_size, *x.shape[1:])
        )

    return jax.tree.map(put, local_batch)


def to_host(tree):
    """Fully replicated (or addressable) arrays -> NumPy, on every process."""

    def get(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return np.asarray(x.addressable_data(0))
        return np.asarray(x)

    return jax.tree.map(get, tree)
