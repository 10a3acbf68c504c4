"""JAX's persistent compilation cache as an opt-in for library users (the ``jcco`` command
opts in itself; nothing changes at import)."""

from __future__ import annotations

import os

__all__ = ["default_cache_dir", "enable_compilation_cache", "atomic_cache_writes"]


def default_cache_dir() -> str:
    """$XDG_CACHE_HOME/jcco_jax/xla (default ~/.cache/jcco_jax/xla)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jcco_jax", "xla")


def enable_compilation_cache(path=None):
    """Opt in to JAX's persistent compilation cache, so that a new Python process reuses the
    programs an earlier one compiled (the ``jcco`` command does this itself; the library
    never does it on import).

    Call it once, before the first solve.  It changes JAX's global configuration
    (``jax_compilation_cache_dir``, and ``jax_persistent_cache_min_compile_time_secs`` = 0:
    every compiled program is kept), and makes the cache's writes whole or nothing
    (:func:`atomic_cache_writes`).  Measured effect: docs/performance.md.

    Args:
        path: the cache folder (created if missing); default: the ``JAX_COMPILATION_CACHE_DIR``
            environment variable if set, else ``$XDG_CACHE_HOME/jcco_jax/xla``
            (``~/.cache/jcco_jax/xla``).

    Returns:
        The folder used (str), or None where it cannot be created (a read-only home: JAX then
        compiles as usual).

    Example (it changes the process's JAX configuration, so it is not run as a doctest;
    ``tests/test_cli.py`` runs it in a fresh process):
        >>> import jcco_jax
        >>> jcco_jax.enable_compilation_cache()                  # doctest: +SKIP
        '/home/me/.cache/jcco_jax/xla'
    """
    path = os.fspath(path) if path is not None else (os.environ.get("JAX_COMPILATION_CACHE_DIR")
                                                     or default_cache_dir())
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return None
    import jax
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    atomic_cache_writes()
    return path


def atomic_cache_writes() -> bool:
    """Make JAX's persistent-cache writes whole or nothing (returns whether it could).

    JAX writes a cache entry in place (``LRUCache.put``: ``path.write_bytes``) and never
    rewrites one that exists, so a process killed mid-write, or a second process reading an
    entry while the first writes it, leaves a truncated entry that every later process
    rejects and compiles past (measured with jax 0.10.2).  Here an entry is written to a
    temporary file in the same folder and renamed into place: readers see the whole entry or
    none, and of two writers of one entry the last rename wins with identical bytes.  Only
    where JAX's cache class has the shape this was written against (a local folder, no size
    limit); otherwise JAX's own ``put`` runs unchanged."""
    try:
        from jax._src import lru_cache
    except ImportError:                                # pragma: no cover - another jax layout
        return False
    cls = getattr(lru_cache, "LRUCache", None)
    original = getattr(cls, "put", None)
    suffix = getattr(lru_cache, "_CACHE_SUFFIX", None)
    if original is None or suffix is None:
        return False
    if getattr(original, "_jcco_atomic", False):
        return True

    def put(self, key, value):
        path = getattr(self, "path", None)
        if not key or getattr(self, "eviction_enabled", True) or not isinstance(path, os.PathLike) \
                or "://" in os.fspath(path):         # JAX's own put where the folder is not local
            return original(self, key, value)
        target = os.path.join(os.fspath(path), f"{key}{suffix}")
        if os.path.exists(target):
            return None
        from ._io import write_atomic
        write_atomic(target, value)
        return None

    put._jcco_atomic = True
    cls.put = put
    return True
