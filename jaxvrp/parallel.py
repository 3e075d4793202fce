"""Data parallelism over devices and hosts, on jax's own machinery.

Training and the k-sweep are written for one global batch; to run them on several
devices, the batch axis of their inputs is split over a 1-D device `Mesh` (axis `AXIS`,
`NamedSharding(mesh, P(AXIS))`) and the parameters and optimiser states are replicated
(`NamedSharding(mesh, P())`). XLA's partitioner (GSPMD) then runs each device's share
of the episodes and inserts the all-reduces the program needs (the gradient, the loss's
means over the batch, the rollout's "has every episode ended"). Nothing here changes
what is computed: a sharded program draws the same episodes and returns the same
results as the single-device one (the PRNG is jax's partitionable threefry), up to the
order of floating-point sums in the reductions over the batch.

Several hosts (or several processes on one host) join one mesh through
`jax.distributed.initialize` (`initialize` below; the `jaxvrp` command's
`--coordinator` / `--num-processes` / `--process-id`, or `--distributed` for the
auto-detection jax does on SLURM, Open MPI and other clusters). Every process runs the
same program on the global arrays and holds its own devices' part of the batch, so each
process plays different instances; only process 0 writes files (`is_main_process`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXIS = "data"  # the mesh axis the batch is split over


def check_device_count(wanted: int) -> None:
    """`ValueError` unless `wanted` devices can form the data-parallel mesh: at most the
    devices of all processes, and, with several processes, exactly all of them (every
    process must hold part of the batch)."""
    if not (isinstance(wanted, int) and wanted >= 1):
        raise ValueError(f"num_devices must be an int >= 1; got {wanted!r}")
    available = jax.device_count()
    procs = jax.process_count()
    if procs > 1 and wanted != available:
        raise ValueError(
            f"num_devices must equal the {available} devices of all {procs} processes "
            f"in a multi-process run (each process holds part of the batch); got {wanted}"
        )
    if wanted <= available:
        return
    raise ValueError(
        f"num_devices must be <= the {available} local device(s); got {wanted} (on CPU, "
        f"split the host into {wanted} devices before jax starts: XLA_FLAGS=--xla_force_"
        f"host_platform_device_count={wanted}, or jax.config.update('jax_num_cpu_devices', "
        f"{wanted}) right after `import jax`; the jaxvrp command does this itself)"
    )


def make_mesh(num_devices: int) -> Mesh:
    """The 1-D mesh (axis `AXIS`) of the first `num_devices` devices (all processes')."""
    check_device_count(num_devices)
    return Mesh(np.asarray(jax.devices()[:num_devices]), (AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """The leading (batch) axis split over `mesh`, every other axis whole."""
    return NamedSharding(mesh, P(AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    """A whole copy on every device of `mesh`."""
    return NamedSharding(mesh, P())


def _put(tree, sharding: NamedSharding):
    """`tree`'s arrays as global arrays on `sharding`. Every process must pass the same
    values (each keeps the slices its own devices hold), so this also works where
    `sharding` spans devices of other processes."""

    def put(x):
        if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            data = put(jax.random.key_data(x))
            return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
        if jax.process_count() == 1:
            return jax.device_put(x, sharding)
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])

    return jax.tree.map(put, tree)


def put_replicated(tree, mesh: Mesh):
    """`tree` copied whole onto every device of `mesh`."""
    return _put(tree, replicated(mesh))


def put_batch(tree, mesh: Mesh):
    """`tree`'s leading axis split over `mesh` (it must divide by the mesh's size)."""
    return _put(tree, batch_sharding(mesh))


def constrain_batch(tree, mesh: Mesh | None):
    """Inside `jit`: `tree`'s leading axis split over `mesh` (no-op for None)."""
    if mesh is None:
        return tree
    return jax.lax.with_sharding_constraint(tree, batch_sharding(mesh))


def to_host(tree):
    """`tree`'s arrays as NumPy on this process, gathered from every process where an
    array is split over devices of others."""
    if jax.process_count() == 1:
        return jax.tree.map(np.asarray, tree)
    from jax.experimental import multihost_utils

    def get(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)

    return jax.tree.map(get, tree)


# ---------------------------------------------------------------- processes


def split_cpu_devices(n: int) -> None:
    """Lets `--num-devices N` run data-parallel on a CPU host: jax's CPU platform is
    split into N devices (`jax_num_cpu_devices`, the in-process form of XLA_FLAGS=
    --xla_force_host_platform_device_count=N), unless XLA_FLAGS already sets a count or
    jax has started (then the devices are what they are, and `make_train` says if too
    few). A GPU or TPU platform is not affected."""
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "") or n <= 1:
        return
    try:
        jax.config.update("jax_num_cpu_devices", max(n, jax.config.jax_num_cpu_devices))
    except RuntimeError:  # jax's backends are already up
        pass


def initialize(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    local_device_ids: Sequence[int] | None = None,
) -> None:
    """Joins this process to a multi-process run (`jax.distributed.initialize`): with
    no arguments, jax detects the cluster (SLURM, Open MPI, Kubernetes, ...); else the
    coordinator's `host:port` (process 0 listens there), the number of processes and
    this one's id 0..P-1. Call it before anything else uses jax. On CPU the processes
    exchange data through gloo."""
    given = [coordinator_address, num_processes, process_id]
    if any(v is not None for v in given) and any(v is None for v in given):
        raise ValueError(
            "a multi-process run needs all of --coordinator HOST:PORT, --num-processes P "
            "and --process-id I (or none of them, with --distributed, to let jax detect "
            f"the cluster); got coordinator={coordinator_address!r}, "
            f"num_processes={num_processes!r}, process_id={process_id!r}"
        )
    if num_processes is not None:
        if not (isinstance(num_processes, int) and num_processes >= 1):
            raise ValueError(f"num_processes must be an int >= 1; got {num_processes!r}")
        if not (isinstance(process_id, int) and 0 <= process_id < num_processes):
            raise ValueError(
                f"process_id must be an int in 0..{num_processes - 1}; got {process_id!r}"
            )
    try:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except (AttributeError, KeyError, RuntimeError, ValueError):  # not in every version
        pass
    jax.distributed.initialize(
        coordinator_address=coordinator_address,
        num_processes=num_processes,
        process_id=process_id,
        local_device_ids=local_device_ids,
    )


def is_main_process() -> bool:
    """Whether this process writes the run's files (process 0; always in one process)."""
    return jax.process_index() == 0


def raise_together(error: Exception | None, what: str) -> None:
    """After process 0 tried `what` (`error`: what it raised, or None elsewhere and on
    success): every process raises if process 0 failed, so none is left waiting at the
    next collective. With one process, re-raises `error`."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        failed = bool(multihost_utils.broadcast_one_to_all(np.int32(error is not None)))
        if failed and error is None:
            raise RuntimeError(f"process 0 failed to {what} (its log has the error)")
    if error is not None:
        raise error


def barrier(name: str) -> None:
    """Waits until every process reaches `name` (nothing with one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
