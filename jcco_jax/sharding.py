"""Batches split over the local devices: schedules and instances (seeds) across accelerators.

The batched computations of this library (costing a chunk of schedules, stage tables of a
stack of instances) are maps over a leading axis with everything else replicated, so
they shard trivially: :func:`sharded_batch_map` wraps a per-batch function in
``shard_map`` over a one-dimensional :class:`jax.sharding.Mesh` of the local devices
(axis ``"batch"``), each device computing its contiguous slice.  Every element is
computed by the same program on its device, so results equal one device's (bitwise, or to
the last bit where a different batch width vectorises the same program differently).

On one device the wrapper is the plain function (no mesh, no overhead).  For several
hosts, start every process with ``jax.distributed.initialize()`` (coordinator address,
process count and id, or the cluster's environment) before the first JAX call; then build
the mesh over ``jax.devices()`` (all hosts' devices) with :func:`device_mesh(global_=True)`
and give each process the same chunk indices: each host computes the shards of its
local devices.
"""

from __future__ import annotations

import os
from typing import Callable, MutableMapping, Optional, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, PartitionSpec

try:  # public since JAX 0.6
    from jax import shard_map as _shard_map
except ImportError:  # pragma: no cover - older JAX
    from jax.experimental.shard_map import shard_map as _shard_map

__all__ = ["AXIS", "device_mesh", "sharded_batch_map", "pad_to_multiple", "pad_batch", "host_cores_as_devices"]

AXIS = "batch"


def host_cores_as_devices(environ: MutableMapping[str, str] = os.environ, cores: Optional[int] = None) -> bool:
    """Opt-in, for scripts, before JAX starts its CPU backend: ask XLA for one host device per
    usable core, so that the sharded batches are split over the cores of a CPU-only machine.
    Measured on the project's 2-core machine (bench/bench_exhaustive.py --host-devices): the
    whole-path-per-schedule search ran 1.13-1.28x faster, the default shared-prefix search
    not faster (15.4 s against 14.2 s), so nothing calls it by default.  Leaves a device
    count the user set in ``XLA_FLAGS`` alone; no effect once a backend is running.
    Returns whether it set the flag."""
    flags = environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags:
        return False
    n = cores or (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)
    if n <= 1:
        return False
    environ["XLA_FLAGS"] = (flags + f" --xla_force_host_platform_device_count={n}").strip()
    return True


def device_mesh(devices: Optional[int] = None, global_: bool = False) -> Optional[Mesh]:
    """A 1-D mesh over the first ``devices`` local devices (all by default); None for one.

    ``global_`` uses ``jax.devices()`` (every process's devices, after
    ``jax.distributed.initialize``) instead of the local ones.
    """
    devs = jax.devices() if global_ else jax.local_devices()
    if devices is not None:
        if devices < 1 or devices > len(devs):
            raise ValueError(f"devices: expected 1..{len(devs)}, got {devices}")
        devs = devs[:devices]
    if len(devs) == 1:
        return None
    return Mesh(np.asarray(devs), (AXIS,))


def pad_to_multiple(n: int, mesh: Optional[Mesh]) -> int:
    """The smallest multiple of the mesh size that is >= n."""
    d = 1 if mesh is None else mesh.size
    return -(-n // d) * d


def sharded_batch_map(f: Callable, mesh: Optional[Mesh], batched: Sequence[bool], out_batched=True) -> Callable:
    """``f`` with the leading axis of the arguments flagged in ``batched`` split over ``mesh``.

    f(*args) must map a batch (leading axis) to outputs with the same leading axis (where
    ``out_batched``; a bool or a pytree-prefix of bools).  The batch size must be a
    multiple of the mesh size (:func:`pad_to_multiple`).  Unbatched arguments are
    replicated.  Returns f itself when ``mesh`` is None.
    """
    if mesh is None:
        return f
    spec = lambda b: PartitionSpec(AXIS) if b else PartitionSpec()  # noqa: E731
    in_specs = tuple(spec(b) for b in batched)
    out_specs = jax.tree_util.tree_map(spec, out_batched)
    try:
        return _shard_map(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)
    except TypeError:  # pragma: no cover - JAX before the check_rep -> check_vma rename
        return _shard_map(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_rep=False)


def pad_batch(tree, size: int):
    """Pad every leaf's leading axis to ``size`` by repeating its last element."""
    import jax.numpy as jnp

    def pad(a):
        n = a.shape[0]
        return a if n == size else jnp.concatenate([a, jnp.repeat(a[-1:], size - n, axis=0)])

    return jax.tree_util.tree_map(pad, tree)
