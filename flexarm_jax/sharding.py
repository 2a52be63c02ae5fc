"""Scale-out of batched evaluations across devices with `jax.sharding`.

A batch of independent runs is split along its leading axis over a one-dimensional device
`Mesh` (axis name ``"batch"``): every device runs the vmapped simulation on its own slice with
`jax.shard_map`, and no data moves between devices until the results are gathered. The same
code runs on

- several CPU devices (``XLA_FLAGS=--xla_force_host_platform_device_count=N`` set before JAX is
  imported),
- several GPUs of one machine (all visible devices are used by default),
- several hosts after `jax.distributed.initialize()` (every process runs the same program; each
  one builds the same host data, places only its local shards, and the results are gathered with
  `multihost_utils.process_allgather`).

See docs/sweeps.md for how to launch the multi-GPU and multi-host cases.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from .errors import ValidationError

BATCH_AXIS = "batch"


def batch_mesh(devices: int | Sequence | None = None) -> Mesh:
    """A 1-D mesh with axis ``"batch"`` over ``devices``.

    Args:
      devices: None for every visible device (all hosts after `jax.distributed.initialize`),
        an int N for the first N of them, or an explicit sequence of devices.
    """
    available = jax.devices()
    if devices is None:
        chosen = list(available)
    elif isinstance(devices, int) and not isinstance(devices, bool):
        if not 1 <= devices <= len(available):
            raise ValidationError(
                f"devices must be between 1 and the {len(available)} visible device(s); "
                f"got {devices}"
            )
        chosen = list(available[:devices])
    else:
        chosen = list(devices)
        if not chosen:
            raise ValidationError("devices must not be an empty sequence")
    return Mesh(np.asarray(chosen, dtype=object), (BATCH_AXIS,))


def resolve_mesh(mesh) -> Mesh | None:
    """Normalise the ``mesh`` argument of the sweep functions.

    "auto": a mesh over all visible devices when there is more than one, else None (plain jit);
    None: no sharding; an int: the first N devices; a `Mesh`: used as given (its first axis is
    the batch axis only if it is named ``"batch"``).
    """
    if isinstance(mesh, str):
        if mesh != "auto":
            raise ValidationError(
                f"mesh must be 'auto', None, a device count or a Mesh; got {mesh!r}"
            )
        return batch_mesh() if jax.device_count() > 1 else None
    if mesh is None or isinstance(mesh, Mesh):
        if isinstance(mesh, Mesh) and BATCH_AXIS not in mesh.axis_names:
            raise ValidationError(
                f"mesh must have an axis named {BATCH_AXIS!r}; got {mesh.axis_names}"
            )
        return mesh
    return batch_mesh(mesh)


def mesh_size(mesh: Mesh | None) -> int:
    """Number of devices the batch axis is split over (1 without a mesh)."""
    return 1 if mesh is None else int(mesh.shape[BATCH_AXIS])


def round_up(n: int, multiple: int) -> int:
    """Smallest multiple of ``multiple`` that is >= n."""
    return int(math.ceil(n / multiple) * multiple)


def batch_jit(fn: Callable, mesh: Mesh | None) -> Callable:
    """jit ``fn(shared, batched)``; with a mesh, shard ``batched`` and the output over devices.

    ``shared`` is replicated on every device, every leaf of ``batched`` and of the output has a
    leading batch axis split over the mesh axis ``"batch"`` (its length must be a multiple of
    the mesh size). Without a mesh this is plain `jax.jit`.
    """
    if mesh is None:
        return jax.jit(fn)
    mapped = jax.shard_map(
        fn, mesh=mesh, in_specs=(P(), P(BATCH_AXIS)), out_specs=P(BATCH_AXIS), check_vma=False
    )
    return jax.jit(mapped)


def host_leaves(tree):
    """Every leaf as a NumPy array of JAX's canonical dtype (float32 unless x64 is enabled)."""
    return jax.tree.map(lambda x: np.asarray(jnp.asarray(x)), tree)


def _global_array(x: np.ndarray, sharding: NamedSharding):
    # Each process reads only the slices of its addressable devices from the (identical)
    # host array, so this also builds correct global arrays on several hosts.
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])


def put_replicated(tree, mesh: Mesh | None):
    """Place ``tree`` (host arrays) on every device of ``mesh`` (unchanged without a mesh)."""
    if mesh is None:
        return tree
    sharding = NamedSharding(mesh, P())
    return jax.tree.map(lambda x: _global_array(np.asarray(x), sharding), tree)


def put_batched(tree, mesh: Mesh | None):
    """Split every leaf of ``tree`` (host arrays, leading batch axis) over ``mesh``."""
    if mesh is None:
        return tree
    sharding = NamedSharding(mesh, P(BATCH_AXIS))
    n = mesh_size(mesh)
    for leaf in jax.tree.leaves(tree):
        if np.shape(leaf)[0] % n:
            raise ValidationError(
                f"batch length {np.shape(leaf)[0]} is not a multiple of the {n} mesh devices"
            )
    return jax.tree.map(lambda x: _global_array(np.asarray(x), sharding), tree)


def to_host(tree):
    """Fetch a (possibly sharded, possibly multi-host) pytree of arrays as NumPy arrays.

    Arrays spread over several processes are all-gathered (a collective: every process must
    call this), so every process gets the whole result.
    """
    leaves = jax.tree.leaves(tree)
    if any(isinstance(x, jax.Array) and not x.is_fully_addressable for x in leaves):
        from jax.experimental import multihost_utils

        return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))
    return jax.tree.map(np.asarray, tree)


def describe(mesh: Mesh | None) -> dict:
    """Plain-Python description of where a batch runs (for logs and result files)."""
    devices = jax.devices()[:1] if mesh is None else list(mesh.devices.flat)
    return {
        "sharded": mesh is not None,
        "n_devices": len(devices),
        "platform": devices[0].platform,
        "device_kinds": sorted({d.device_kind for d in devices}),
        "n_processes": jax.process_count(),
    }


def initialize_distributed(coordinator_address=None, num_processes=None, process_id=None):
    """Start multi-process JAX (`jax.distributed.initialize`); call before any JAX computation.

    With no arguments the cluster is auto-detected (SLURM, Open MPI, ...). CPU collectives use
    gloo, so several CPU processes (e.g. on one machine, for testing) can gather results too.
    After this, `jax.devices()` lists the devices of every process and the sweeps shard over all
    of them.
    """
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    kwargs = {
        "coordinator_address": coordinator_address,
        "num_processes": num_processes,
        "process_id": process_id,
    }
    jax.distributed.initialize(**{k: v for k, v in kwargs.items() if v is not None})


@contextlib.contextmanager
def native_stdout_to_stderr(enabled: bool = True):
    """Send file descriptor 1 to stderr inside the block (also for C++ libraries).

    Collective backends print connection messages on stdout (gloo: "[Gloo] Rank 0 is
    connected ..."); commands whose stdout is JSON wrap their distributed work in this.
    """
    if not enabled:
        yield
        return
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
