"""Batches split over devices: schedules and instances (seeds) across accelerators and hosts.

The batched computations of this library (costing a chunk of schedules, stage tables of a
stack of instances) are maps over a leading axis with everything else replicated, so
they shard trivially: :func:`sharded_batch_map` wraps a per-batch function in
``shard_map`` over a one-dimensional :class:`jax.sharding.Mesh` of the local devices
(axis ``"batch"``), each device computing its contiguous slice.  Every element is
computed by the same program on its device, so results equal one device's (bitwise, or to
the last bit where a different batch width vectorises the same program differently).

On one device the wrapper is the plain function (no mesh, no overhead).

Several hosts (or several processes on one host): start every process with
``jax.distributed.initialize(...)`` (coordinator address, process count and id, or the
cluster's environment) before the first JAX computation (on CPUs also
``jax.config.update("jax_cpu_collectives_implementation", "gloo")``), then run the *same*
script with the same arguments in every process.  Once ``jax.process_count() > 1`` the
mesh spans every process's devices (:func:`device_mesh`), each process computes the
shards of its own devices, and :func:`to_host` gathers the results, so
``exhaustive_search``, ``run_experiment`` and ``relax_search_batch`` return the same
answer in every process (tested with 2 processes x 2 CPU devices over gloo against one
device).
"""

from __future__ import annotations

import functools
import os
from typing import Callable, MutableMapping, Optional, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from .programs import register_cache

try:  # public since JAX 0.6
    from jax import shard_map as _shard_map
except ImportError:  # pragma: no cover - older JAX
    from jax.experimental.shard_map import shard_map as _shard_map

__all__ = ["AXIS", "device_mesh", "default_devices", "sharded_batch_map", "pad_to_multiple", "pad_batch",
           "replicate", "to_host", "host_cores_as_devices"]

AXIS = "batch"


def host_cores_as_devices(environ: MutableMapping[str, str] = os.environ, cores: Optional[int] = None) -> bool:
    """Opt-in, for scripts, before JAX starts its CPU backend: ask XLA for one host device per
    usable core, so that the sharded batches are split over the cores of a CPU-only machine.
    Nothing calls it by default: the default shared-prefix exhaustive search already keeps
    the cores busy within one device, so splitting gains little there (only the
    whole-path-per-schedule search gains clearly; bench/bench_exhaustive.py compares both).
    Leaves a device count the user set in ``XLA_FLAGS`` alone; no effect once a backend is
    running.  Returns whether it set XLA's device-count option."""
    flags = environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags:
        return False
    n = cores or (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)
    if n <= 1:
        return False
    environ["XLA_FLAGS"] = (flags + f" --xla_force_host_platform_device_count={n}").strip()
    return True


def device_mesh(devices: Optional[int] = None, global_: Optional[bool] = None) -> Optional[Mesh]:
    """A 1-D mesh over the first ``devices`` devices (all by default); None for one.

    ``global_`` (default: whether several processes run, after ``jax.distributed.initialize``)
    uses ``jax.devices()``, every process's devices, instead of the local ones; then every
    process must take part, so ``devices`` must be None or all of them.
    """
    if global_ is None:
        global_ = jax.process_count() > 1
    devs = jax.devices() if global_ else jax.local_devices()
    if devices is not None:
        if devices < 1 or devices > len(devs):
            raise ValueError(f"devices: expected 1..{len(devs)}, got {devices}")
        if global_ and jax.process_count() > 1 and devices != len(devs):
            raise ValueError(f"devices: with {jax.process_count()} processes every device takes part "
                             f"(None or {len(devs)}), got {devices}")
        devs = devs[:devices]
    if len(devs) == 1:
        return None
    return Mesh(np.asarray(devs), (AXIS,))


def default_devices(n: int) -> Optional[int]:
    """Devices for a batch of ``n``: as many local devices as there are elements (no device
    idles on padding copies), or all of them (None) when several processes run."""
    return None if jax.process_count() > 1 else max(1, min(n, jax.local_device_count()))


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


def replicate(tree, mesh: Optional[Mesh]):
    """``tree`` placed once on every device of ``mesh`` (unchanged when ``mesh`` is None), so
    that repeated calls of a sharded program do not transfer it again."""
    if mesh is None:
        return tree
    return _replicator(mesh)(tree)


@functools.lru_cache(maxsize=16)
def _replicator(mesh: Mesh):
    """jit of the identity onto every device of ``mesh``, one per mesh (so one compilation per
    shape); a program rather than device_put, since it also gathers arrays sharded over other
    processes."""
    from jax.sharding import NamedSharding
    return jax.jit(lambda t: t, out_shardings=NamedSharding(mesh, PartitionSpec()))


register_cache(_replicator.cache_clear)       # its jitted functions go with JAX's caches (jcco_jax.programs)


def to_host(tree):
    """NumPy copies of the arrays of ``tree``; an array spread over several processes' devices
    is gathered first (every process gets the whole array)."""
    def get(a):
        if isinstance(a, jax.Array) and not a.is_fully_addressable:
            from jax.experimental import multihost_utils
            return np.asarray(multihost_utils.process_allgather(a, tiled=True))
        return np.asarray(a)

    return jax.tree_util.tree_map(get, tree)


def pad_batch(tree, size: int):
    """Pad every leaf's leading axis to ``size`` by repeating its last element."""
    import jax.numpy as jnp

    def pad(a):
        n = a.shape[0]
        return a if n == size else jnp.concatenate([a, jnp.repeat(a[-1:], size - n, axis=0)])

    return jax.tree_util.tree_map(pad, tree)
