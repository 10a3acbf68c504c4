"""Small float64 linear-algebra kernels shared by the filter and the Riccati recursion.

Both kernels are sequential rank-1 eliminations that *skip* pivots whose remaining value
is below a tolerance relative to the pivot's starting value.  For a PSD matrix this is
exact in exact arithmetic: a vanishing Schur-complement pivot means the whole row and
column vanish.  It is what makes singular covariances (exact sharing, zero noise, already
known components) and singular cost blocks safe without SVD-based pseudo-inverses, and
it batches well under vmap (elementwise work, no LAPACK calls).
"""

from __future__ import annotations

import contextlib
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["RTOL", "BLOCKED_MIN", "psd_solve", "elimination_panel", "block_size", "blocks_of", "sym", "check_float64", "x64", "as_jax", "block_offsets", "concrete", "on_cpu", "to_device",
           "available_memory_bytes"]

#: Relative pivot tolerance, tied to float64: about 5e4 machine epsilons (1.1e-11).
RTOL = 5e4 * float(np.finfo(np.float64).eps)
_TINY = float(np.finfo(np.float64).tiny)


def sym(M):
    """Symmetric part of a (..., n, n) array."""
    return 0.5 * (M + jnp.swapaxes(M, -1, -2))


def check_float64(*arrays, where: str = "jcco_jax") -> None:
    """Trace-time guard: refuse anything but float64 (never silently run in float32)."""
    for a in arrays:
        dt = getattr(a, "dtype", None)
        if dt is not None and dt != jnp.float64:
            raise TypeError(
                f"{where}: expected float64 arrays, got {dt}; enable 64-bit JAX with "
                "jax.config.update('jax_enable_x64', True) or use the public API, which does"
            )


def x64(fn):
    """Run ``fn`` with 64-bit JAX enabled (the public API is wrapped with this)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        ctx = contextlib.nullcontext() if jax.config.jax_enable_x64 else jax.enable_x64(True)
        with ctx:
            return fn(*args, **kwargs)

    return wrapper


def concrete(x):
    """``x`` as a NumPy array, or None while it is traced (no values to check then)."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def on_cpu(x) -> bool:
    """Whether the array ``x`` lives on CPU devices (the default backend's answer for an
    array that is not concrete)."""
    try:
        return all(d.platform == "cpu" for d in x.devices())
    except AttributeError:
        return jax.default_backend() == "cpu"


def available_memory_bytes():
    """Memory this process can still allocate, in bytes: the smaller of the system's
    MemAvailable and the cgroup (v2 or v1) limit minus usage; None when neither is known."""
    vals = []
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    vals.append(int(line.split()[1]) * 1024)
    except (OSError, ValueError, IndexError):
        pass
    for lim_path, use_path in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                               ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            with open(lim_path) as f:
                lim = f.read().strip()
            with open(use_path) as f:
                use = int(f.read().strip())
            if lim != "max" and int(lim) < (1 << 60):
                vals.append(max(0, int(lim) - use))
            break
        except (OSError, ValueError):
            continue
    if not vals:
        try:
            vals.append(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
        except (ValueError, OSError, AttributeError):
            return None
    return min(vals)


def block_offsets(sizes) -> np.ndarray:
    """[0, s_1, s_1 + s_2, ...] (int): where each agent's block of a joint vector starts
    (agent i's entries are ``[o[i], o[i + 1])``)."""
    return np.concatenate([[0], np.cumsum(np.asarray(sizes, dtype=np.int64))]).astype(int)


def as_jax(tree):
    """numpy pytree -> jax arrays: floats as float64, integer index arrays kept integer."""
    def conv(a):
        a = np.asarray(a)
        return to_device(a, np.int64 if np.issubdtype(a.dtype, np.integer) else np.float64)
    return jax.tree_util.tree_map(conv, tree)


def to_device(a, dtype) -> jax.Array:
    """A private copy of ``a`` as a ``dtype`` jax array on the default device (uncommitted,
    like ``jnp.asarray``).  ``jnp.asarray`` of a NumPy array compiles a small program per
    shape (about 35 ms each on the first call); a transfer compiles nothing.  The copy is
    the transfer's own, as the transfer may read it after this returns."""
    return jax.device_put(np.array(a, dtype=dtype, copy=True))


#: matrices of at least this order are eliminated in blocks (:func:`elimination_panel`)
BLOCKED_MIN = 128


def block_size(n: int) -> int:
    """The block of a blocked elimination of order n: 32 below 512, else 64."""
    return 32 if n < 512 else 64


def elimination_panel(SC, ks, pivot):
    """The product of b elementary eliminations M_j = I + u_j e_{k_j}' (j = 0..b-1, in
    order) as I + U E', E = [e_{k_0} ... e_{k_{b-1}}]: returns (U (n, b), ok (b,)).

    SC: (n, b) the columns ks (b,) of the matrix S before the first; ``pivot(j, col)`` ->
    (u_j (n,), ok) from column k_j of M_{j-1} ... M_0 S (computed here as
    SC[:, j] + U SC[ks, j], O(n b)).  Then M_{b-1} ... M_0 S = S + U S[ks] is one
    matrix product (BLAS 3) where b rank-1 updates of S would each stream all of it.
    Exact algebra: (I + u e_k')(I + U E') = I + (U + u (U[k] + e_j')) E' as e_k = E e_j
    (repeated ks included)."""
    n, b = SC.shape
    eye = jnp.eye(b, dtype=SC.dtype)

    def step(j, carry):
        U, oks = carry
        col = SC[:, j] + U @ SC[ks, j]
        u, ok = pivot(j, col)
        return U + jnp.outer(u, U[ks[j]] + eye[j]), oks.at[j].set(ok)

    return jax.lax.fori_loop(0, b, step, (jnp.zeros((n, b), SC.dtype), jnp.zeros(b, bool)))


def blocks_of(n: int, b: int):
    """(n_pad, (n_pad // b, b) int indices 0..n_pad-1): an order padded to a multiple of b."""
    n_pad = -(-n // b) * b
    return n_pad, jnp.arange(n_pad).reshape(-1, b)


def _psd_solve_blocked(M, b2, rtol: float):
    """:func:`psd_solve`'s Gauss-Jordan elimination, the same pivots in the same order with
    the same skip rule, b pivots at a time (:func:`elimination_panel`).

    M is first scaled to unit diagonal (D^-1/2 M D^-1/2, D = diag(M); a zero diagonal entry
    left as it is), so that every pivot is at most 1: the panel writes pivot row k's update
    as S[k] (1 + (1/p - 1)), which keeps 1/p to rounding only when 1/p is not far below 1
    (unscaled, a matrix of entries 1e13 lost 7e-3 of the solution, 1e3 4e-13).  The skip
    rule reads the same: p / d_k > rtol."""
    n = M.shape[0]
    d = jnp.diagonal(M)
    c = jnp.where(d > 0, 1.0 / jnp.sqrt(jnp.where(d > 0, d, 1.0)), 1.0)
    M = M * c[:, None] * c[None, :]
    b2 = b2 * c[:, None]
    n_pad, ks_all = blocks_of(n, block_size(n))
    S = jnp.zeros((n_pad, n_pad), M.dtype).at[:n, :n].set(M)     # padding: pivots 0, skipped
    r = jnp.zeros((n_pad, b2.shape[1]), M.dtype).at[:n].set(b2)
    d0 = jnp.maximum(jnp.diagonal(S), 0.0)          # a diagonal rounded below 0 is 0 (psd_solve)

    def block(i, carry):
        S, r, done = carry
        ks = ks_all[i]

        def pivot(j, col):
            k = ks[j]
            p = col[k]
            ok = p > rtol * d0[k] + _TINY
            ps = jnp.where(ok, p, 1.0)
            u = (-col / ps).at[k].set(1.0 / ps - 1.0)      # rows i != k: minus col_i row; row k: / p
            return jnp.where(ok, u, 0.0), ok

        U, ok = elimination_panel(S[:, ks], ks, pivot)
        return S + U @ S[ks], r + U @ r[ks], done.at[ks].set(ok)

    S, r, done = jax.lax.fori_loop(0, ks_all.shape[0], block, (S, r, jnp.zeros(n_pad, bool)))
    return jnp.where(done[:, None], r, 0.0)[:n] * c[:, None]


def psd_solve(M, b, rtol: float = RTOL, unroll=None):
    """A solution x of M x = b for symmetric PSD M, b in range(M) (a minimiser of x'Mx/2 - b'x).

    M: (n, n); b: (n,) or (n, m).  Gauss-Jordan elimination in a fixed pivot order; a
    pivot below ``rtol`` times its starting diagonal (0 where rounding left it below 0) is
    skipped and its unknown set to 0.
    When M is singular the minimiser is not unique; the minimum value is.  ``unroll``:
    unroll the elimination loop (default: for n <= 32; False compiles faster).  From
    n = :data:`BLOCKED_MIN` on (unless ``unroll``) the same elimination runs in blocks
    (:func:`elimination_panel`): each pivot's rank-1 update of the whole matrix was bound
    by memory traffic there (docs/numerics.md).
    """
    vec = b.ndim == 1
    b2 = b[:, None] if vec else b
    n = M.shape[0]
    if n >= BLOCKED_MIN and not unroll:
        x = _psd_solve_blocked(M, b2, rtol)
        return x[:, 0] if vec else x
    d0 = jnp.maximum(jnp.diagonal(M), 0.0)          # rounded below 0: 0 (the threshold stays >= _TINY)
    eye = jnp.eye(n, dtype=M.dtype)

    def body(k, carry):
        S, r, done = carry
        p = S[k, k]
        ok = p > rtol * d0[k] + _TINY
        p_safe = jnp.where(ok, p, 1.0)
        row, rk = S[k] / p_safe, r[k] / p_safe
        col = S[:, k] * (1.0 - eye[k])          # multipliers of the other rows
        # eliminate column k from every other row; row k becomes the normalised pivot row
        S_new = (S - jnp.outer(col, row)).at[k].set(row)
        r_new = (r - jnp.outer(col, rk)).at[k].set(rk)
        S = jnp.where(ok, S_new, S)
        r = jnp.where(ok, r_new, r)
        done = done.at[k].set(ok)
        return S, r, done

    S, r, done = jax.lax.fori_loop(0, n, body, (M, b2, jnp.zeros(n, dtype=bool)),
                                   unroll=(n <= 32) if unroll is None else bool(unroll))
    x = jnp.where(done[:, None], r, 0.0)
    return x[:, 0] if vec else x
