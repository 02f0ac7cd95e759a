"""Data parallelism over devices with ``jax.sharding``: a 1-D mesh, sharded batches, replicated state.

The training loop (:class:`ssconv_jax.training.loop.Trainer`) uses these helpers for any device count:
parameters, batch statistics and optimiser state are replicated on every device of a 1-D mesh
whose only axis is ``"data"``; each batch is split along its leading (sample) axis. Under ``jit``
XLA partitions the step over the mesh (GSPMD), so means over the batch - the loss and the
batch-norm statistics - are global means, computed with an all-reduce: N devices give the same
loss and parameters as one device, up to float summation order.

Single host, N devices: nothing to do beyond ``TrainConfig(devices=N)`` (``None`` = all).
On CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (set before jax is imported)
simulates N devices.

Multi-host (several processes, each with its local devices): call
:func:`initialize_distributed` (``jax.distributed.initialize``) in every process before any other
jax call, then run the same program in each. The mesh spans ``jax.devices()`` (all processes'
devices). Batches can reach the devices two ways (:func:`shard_batch`):

* ``process_local=False`` (what the Trainer does): every process passes the same *global* batch
  (``batch_fn`` is a pure function of the step, so every process computes it identically) and
  only its own devices' rows are transferred (``jax.make_array_from_callback``);
* ``process_local=True``: each process passes only its own rows (its slice of the global batch,
  ``local_batch = global_batch / process_count``), assembled with
  ``jax.make_array_from_process_local_data``.

Tested: single-process meshes of 1 and 2 (simulated CPU) devices, and 2 CPU processes joined by
a localhost coordinator (tests/training/test_distributed.py) that train to exactly the parameters
of one process with 2 devices.

Launching on a cluster (the same program on every host, e.g. one process per GPU host)::

    # on every host; process 0's address must be reachable from all of them
    ssconv_jax.training.parallel.initialize_distributed("host0:1234", num_processes=4,
                                                        process_id=RANK)
    # ... then build the Trainer (TrainConfig(devices=None): the mesh spans every host's GPUs)

On Slurm or Open MPI (``srun`` / ``mpirun``) the three arguments are read from the environment
and can be omitted. Each process must compute the same global batch for a step (``batch_fn``
pure in the step). Checkpointing (orbax) from several processes is not tested here: the test
trains with ``out_dir=None``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["DATA_AXIS", "batch_sharding", "initialize_distributed", "make_mesh", "mesh_size",
           "place", "replicate", "replicated_sharding", "shard_batch"]

#: The mesh axis that batches are split along.
DATA_AXIS = "data"


def make_mesh(devices: int | Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D device mesh with the axis ``"data"``.

    Args:
      devices: None for every device (``jax.devices()``: on a single host its local devices,
        after :func:`initialize_distributed` those of all processes); an int n for the first n
        of ``jax.devices()`` (single process only, unless n is all of them); or a sequence of
        devices.

    Raises ValueError naming ``devices`` when the request cannot be met.
    """
    available = jax.devices()
    if devices is None:
        chosen = list(available)
    elif isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        n = int(devices)
        if not 1 <= n <= len(available):
            raise ValueError(f"devices: asked for {n} devices, {len(available)} available "
                             f"({available[0].platform}); on CPU set XLA_FLAGS="
                             f"--xla_force_host_platform_device_count={max(n, 1)} before importing jax")
        if jax.process_count() > 1 and n != len(available):
            raise ValueError(f"devices: with {jax.process_count()} processes the mesh must span all "
                             f"{len(available)} devices (or pass the devices themselves), got {n}")
        chosen = available[:n]
    else:
        chosen = list(devices)
        if not chosen:
            raise ValueError("devices: an empty sequence of devices")
    return Mesh(np.asarray(chosen, dtype=object), (DATA_AXIS,))


def mesh_size(mesh: Mesh) -> int:
    """Number of devices in ``mesh``."""
    return int(mesh.devices.size)


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading axis split over the mesh's ``"data"`` axis: ``PartitionSpec("data")``."""
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def replicated_sharding(mesh: Mesh) -> NamedSharding:
    """A full copy on every device of ``mesh``: ``PartitionSpec()``."""
    return NamedSharding(mesh, PartitionSpec())


def place(tree: Any, sharding: jax.sharding.Sharding) -> Any:
    """``tree`` with every leaf laid out as ``sharding``; leaves that already have exactly this
    sharding are kept as they are (no copy, so donation still frees the caller's buffers). An
    equivalent but different sharding (a single-device array vs a 1-device mesh) is moved,
    since ``jit`` compiles separately for each."""

    def put(x):
        if (isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer)
                and x.sharding == sharding):
            return x
        return jax.device_put(x, sharding)

    return jax.tree.map(put, tree)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Replicate a pytree (parameters, optimiser state) on every device of ``mesh``.

    Multi-host: every process must pass the same values (e.g. from the same seed)."""
    return place(tree, replicated_sharding(mesh))


def shard_batch(batch: Any, mesh: Mesh, *, process_local: bool = False) -> Any:
    """Split every leaf of a batch pytree along its leading axis over ``mesh``.

    Args:
      batch: pytree of arrays (numpy or jax) with a common leading sample axis; rank-0 leaves
        are replicated.
      mesh: from :func:`make_mesh`.
      process_local: False: ``batch`` is the global batch, the same in every process (each
        process transfers only the rows of its own devices). True: ``batch`` holds only this
        process's rows; the global batch is the concatenation over processes in process order.
        The two are the same thing in a single process.

    Returns the batch as global ``jax.Array`` s sharded with ``PartitionSpec("data")``.

    Raises ValueError naming the leaf when its leading axis does not divide evenly over the
    devices (global batch over all devices; with ``process_local``, local rows over this
    process's devices), or when leaves disagree on the batch size.
    """
    sharding = batch_sharding(mesh)
    repl = replicated_sharding(mesh)
    n_dev = mesh_size(mesh)
    n_local = len([d for d in mesh.devices.flat if d.process_index == jax.process_index()])
    sizes: dict[int, str] = {}

    def put(path, x):
        name = jax.tree_util.keystr(path) or "batch"
        if not isinstance(x, jax.Array):
            x = np.asarray(x)
        if x.ndim == 0:
            return jax.device_put(x, repl)
        rows = int(x.shape[0])
        sizes.setdefault(rows, name)
        if len(sizes) > 1:
            shapes = ", ".join(f"{leaf} has {n}" for n, leaf in sizes.items())
            raise ValueError(f"batch: leaves disagree on the batch size (leading axis): {shapes}")
        if process_local:
            if rows % max(n_local, 1):
                raise ValueError(f"batch{name}: {rows} process-local rows do not divide over this "
                                 f"process's {n_local} devices")
            return jax.make_array_from_process_local_data(sharding, x)
        if rows % n_dev:
            raise ValueError(f"batch{name}: batch size {rows} is not divisible by the {n_dev} devices "
                             f"of the mesh; choose batch_size as a multiple of {n_dev}")
        if jax.process_count() == 1:
            return jax.device_put(x, sharding)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree_util.tree_map_with_path(put, batch)


def initialize_distributed(coordinator_address: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None, *, cpu_collectives: str | None = "gloo",
                           **kwargs) -> None:
    """Join a multi-host run: ``jax.distributed.initialize`` (call first, in every process).

    On Slurm, Open MPI and Cloud TPU the arguments are detected from the environment and can be
    left None. Elsewhere pass ``coordinator_address="host0:1234"`` (an address of process 0 that
    every process can reach), ``num_processes`` and this process's ``process_id`` (0-based).
    ``kwargs`` go to ``jax.distributed.initialize`` (e.g. ``local_device_ids``). Afterwards
    ``jax.devices()`` lists every process's devices, ``make_mesh()`` spans all of them and the
    :class:`~ssconv_jax.training.loop.Trainer` shards each global batch over them.

    ``cpu_collectives``: how CPU devices of different processes exchange data
    (``jax_cpu_collectives_implementation``: "gloo", the default of recent jax, or "mpi"); without
    one, a computation spanning CPU processes fails. It does not affect GPU or TPU devices.
    None leaves the setting alone.
    """
    if cpu_collectives is not None:
        jax.config.update("jax_cpu_collectives_implementation", cpu_collectives)
    jax.distributed.initialize(coordinator_address=coordinator_address, num_processes=num_processes,
                               process_id=process_id, **kwargs)
