"""JAX's persistent compilation cache as an opt-in for library users (the ``jcco`` command
opts in itself; nothing changes at import)."""

from __future__ import annotations

import os

__all__ = ["default_cache_dir", "enable_compilation_cache"]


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
    every compiled program is kept).  Measured effect: docs/performance.md.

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
    return path
