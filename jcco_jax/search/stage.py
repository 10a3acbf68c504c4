"""Stage costs f_h(sigma) one at a time, for any number of slots (docs/bounded.md).

The decomposition (docs/decomposition.md) writes every schedule's control cost as

    c~_0 = const + sum_h f_h(sigma_h),

f_h(sigma) the static team cost of stage h when the slots sigma of Z_h are shared.  Its
dynamic program tabulates f_h on all 2^m subsets; here f_h is evaluated for a batch of
(stage, subset) pairs instead, so m is unlimited: the no-sharing CIB covariance of Z_h is
conditioned on the shared slots' components and the stage problem solved on the result.

Conditioning is sequential (one scalar component at a time, skipping a pivot below
``rtol`` of its starting variance, as :func:`jcco_jax._numerics.psd_solve` does), so singular
covariances (noise-free or duplicated observations) are exact; it also avoids a
Cholesky-based Schur complement, whose batched XLA kernels are slow on the CPU.
"""

from __future__ import annotations

import time
from typing import Dict, Iterable, List, NamedTuple, Optional, Sequence, Tuple, Union

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import BLOCKED_MIN, RTOL, block_size, blocks_of, elimination_panel, on_cpu, sym
from ..programs import CompileWatch, one_shot_jit, register_cache
from ..prepared import Compiled, prepared
from ..problem import Problem
from ..structure import InfoStructure
from ..core.team import active_entries, decomposition_tables, no_sharing_basis, stage_value

__all__ = ["StageData", "stage_data", "stage_values", "StageOracle", "DeadlineReached", "condition",
           "conditioned_sigma", "mask_bits"]

_TINY = float(np.finfo(np.float64).tiny)


class StageData(NamedTuple):
    """Per-stage inputs of f_h (a pytree of arrays; H stages, n = n_Z, m slots, d = max d_y).

    Sigma:   (H, n, n)  no-sharing CIB covariance of Z_h
    Lam:     (H, du, du), K: (H, du, dx)  the centralized Lambda_h, K_h
    fr, fc, fon: (H, n_q)  free prescription entries (row, Z_h column, 1 if real)
    comp:    (H, m, d) int  Z_h components of slot b (padding points at component 0 ...
    comp_on: (H, m, d)      ... and is switched off here)
    """

    Sigma: jnp.ndarray
    Lam: jnp.ndarray
    K: jnp.ndarray
    fr: jnp.ndarray
    fc: jnp.ndarray
    fon: jnp.ndarray
    comp: jnp.ndarray
    comp_on: jnp.ndarray


_basis = one_shot_jit(no_sharing_basis)          # one run per search: compiled for a fast compile


def stage_data(problem: Union[Problem, Compiled], info: Optional[InfoStructure] = None):
    """(const, StageData) of a problem (or a :class:`~jcco_jax.prepared.Compiled`): one
    no-sharing filter run and one Riccati pass.

    const = tr(P_1 Sigma_1) + sum_h tr(P_{h+1} Sigma_{0,h}) (a float).  Call it outside any
    trace (it builds index tables on the host)."""
    c = prepared(problem, check=False, info=info)
    info = c.info
    const, Sigma, Lam, K = _basis(c.params, c.layout)
    tab = decomposition_tables(info, c.problem.alpha, limit=False)
    fr, fc, fon = active_entries(info.layout, info.control_dims, np.asarray(Lam), np.asarray(K))
    data = StageData(Sigma=Sigma, Lam=Lam, K=K, fr=jnp.asarray(fr), fc=jnp.asarray(fc), fon=jnp.asarray(fon),
                     comp=jnp.asarray(tab.comp), comp_on=jnp.asarray(tab.comp_on))
    return float(const), data


def _component_mask(data: StageData, h, mask):
    """Slot mask (m,) of stage h -> component mask (n,) of Z_h."""
    n = data.Sigma.shape[-1]
    on = (mask[:, None] * data.comp_on[h]).reshape(-1)
    return jnp.zeros(n, on.dtype).at[data.comp[h].reshape(-1)].max(on)


def condition(S, comps, on, rtol: float = RTOL):
    """S (n, n) conditioned on its components comps (q,) where on (q,) is 1, one scalar at a
    time (a pivot below ``rtol`` of its starting variance is skipped: already known, exact
    for singular covariances); symmetric.  From n = :data:`~jcco_jax._numerics.BLOCKED_MIN`
    on the same pivots run in blocks (:func:`~jcco_jax._numerics.elimination_panel`)."""
    d0 = jnp.diagonal(S)
    if S.shape[0] >= BLOCKED_MIN:
        return _known_zeroed(_condition_blocked(S, comps, on, rtol), d0, rtol)

    def body(q, S):
        k = comps[q]
        col = S[:, k]
        piv = col[k]
        ok = (on[q] > 0) & (piv > rtol * d0[k] + _TINY)
        return jnp.where(ok, S - jnp.outer(col, col) / jnp.where(ok, piv, 1.0), S)

    return _known_zeroed(sym(jax.lax.fori_loop(0, comps.shape[0], body, S)), d0, rtol)


def _known_zeroed(C, d0, rtol: float):
    """C with the rows and columns of components now known set to 0: those whose variance
    fell to ``rtol`` of its starting value d0 or below (0 in exact arithmetic; what is
    left is rounding, which the stage problem's own pivot rule, relative to C's diagonal,
    would take for information)."""
    live = jnp.diagonal(C) > rtol * d0 + _TINY
    return C * (live[:, None] & live[None, :])


def _condition_blocked(S, comps, on, rtol: float):
    """:func:`condition` b pivots at a time: M_q = I - col e_k' / piv (S - col col' / piv).
    The components switched on are moved to the front in their order (a stable sort: the
    same pivots in the same order) and only their blocks run, so a few shared slots cost a
    few pivots, not one per slot."""
    q = comps.shape[0]
    b = block_size(S.shape[0])
    q_pad, pos = blocks_of(q, b)
    first = jnp.argsort(on <= 0, stable=True)
    comps = jnp.zeros(q_pad, comps.dtype).at[:q].set(comps[first])
    on = jnp.zeros(q_pad, on.dtype).at[:q].set(on[first])            # padding: switched off
    d0 = jnp.diagonal(S)

    def block(i, S):
        ks, ons = comps[pos[i]], on[pos[i]]

        def pivot(j, col):
            k = ks[j]
            piv = col[k]
            ok = (ons[j] > 0) & (piv > rtol * d0[k] + _TINY)
            return jnp.where(ok, -col / jnp.where(ok, piv, 1.0), 0.0), ok

        U, _ = elimination_panel(S[:, ks], ks, pivot)
        return S + U @ S[ks]

    blocks = (jnp.sum(on > 0) + b - 1) // b
    return sym(jax.lax.fori_loop(0, blocks, block, S))


def conditioned_sigma(data: StageData, h, mask, rtol: float = RTOL):
    """Sigma_h conditioned on the components of the slots in mask (m,) 0/1: (n, n)."""
    on = (mask[:, None] * data.comp_on[h]).reshape(-1)
    return condition(data.Sigma[h], data.comp[h].reshape(-1), on, rtol)


def mask_bits(masks: Sequence[int], m: int) -> np.ndarray:
    """Python int bit sets -> (len(masks), m) float 0/1 rows (bit b in column b)."""
    nbytes = (max(1, m) + 7) // 8
    raw = b"".join(int(s).to_bytes(nbytes, "little") for s in masks)
    arr = np.unpackbits(np.frombuffer(raw, np.uint8).reshape(len(masks), nbytes), axis=1, bitorder="little")
    return arr[:, :m].astype(np.float64)


def _stage_value_at(data: StageData, h, mask, rtol: float = RTOL):
    """f_h(mask): Sigma_h conditioned on the shared slots (:func:`conditioned_sigma`), then
    the stage problem solved (psd_solve)."""
    C = conditioned_sigma(data, h, mask, rtol)
    return stage_value(C, data.Lam[h], data.K[h], data.fr[h], data.fc[h], data.fon[h], rtol)


def stage_values(data: StageData, h, mask):
    """f_h for a batch: h (B,) int stage indices (0-based: stage h+1), mask (B, m) 0/1 over
    the slots of that stage; returns (B,).  Pure and jittable (vmapped over the batch)."""
    return jax.vmap(lambda hh, mm: _stage_value_at(data, hh, mm))(h, mask)


_stage_values = jax.jit(stage_values)


_SIZES = (16, 256)
#: On the CPU, a batch's conditioned covariances and stage Hessians are kept within about
#: this many bytes (L3-sized): past it the vmapped eliminations are bound by memory traffic
#: (docs/bounded.md, "Batch sizes on the CPU").
CPU_BATCH_BYTES = 12 * 2 ** 20
#: (batch size, shapes of the StageData arrays) compiled in this process, and the longest
#: first call seen, in seconds (its compilation included, or what the persistent cache saved it)
_COMPILED: Dict[tuple, float] = {}
register_cache(_COMPILED.clear)       # compiled no more once JAX's caches are cleared (jcco_jax.programs)


def batch_sizes(data: StageData) -> Tuple[int, ...]:
    """The oracle's batch sizes for ``data``: (16, 256), capped on the CPU at the largest
    power of two whose batch keeps its (n, n) covariances and (n_q, n_q) Hessians within
    :data:`CPU_BATCH_BYTES`."""
    if not on_cpu(data.Sigma):
        return _SIZES
    n, nq = data.Sigma.shape[-1], data.fr.shape[-1]
    per_item = 8 * (n * n + nq * nq)
    cap = 1 << max(0, int(np.floor(np.log2(max(1.0, CPU_BATCH_BYTES / per_item)))))
    return tuple(sorted({min(s, cap) for s in _SIZES}))


class _NoWatch:
    """A :class:`~jcco_jax.programs.CompileWatch` stand-in for calls that compile nothing."""

    saved = 0.0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None


_NO_WATCH = _NoWatch()


class DeadlineReached(Exception):
    """Raised by :meth:`StageOracle.ensure` when its deadline would pass before the next
    batch is done; every value computed until then stays in the memo."""


class StageOracle:
    """Host-side memo of f_h(sigma), sigma a Python int bit set over the slots of stage h.

    Values are computed in padded batches of fixed sizes (one compiled program per size
    and problem shape).  Holds only concrete arrays, built outside any trace.  With a
    deadline, :meth:`ensure` keeps to it: it measures the first compilation and each
    batch size's run time, compiles no new size and starts no batch that would end past
    the deadline (falling back to sizes already compiled), and raises
    :class:`DeadlineReached` instead.
    """

    def __init__(self, data: StageData, m: int):
        self.data = data
        self.m = max(1, m)
        self.cache: Dict[Tuple[int, int], float] = {}
        self.evaluations = 0
        self.run_seconds: Dict[int, float] = {}          # size -> run time (recent, decaying max)
        self._shapes = tuple(x.shape for x in data)
        self.sizes = batch_sizes(data)

    def _compiled(self, size: int) -> bool:
        return (size, self._shapes) in _COMPILED

    @staticmethod
    def _compile_seconds() -> Optional[float]:
        return max(_COMPILED.values()) if _COMPILED else None

    def _bits(self, masks: Sequence[int]) -> np.ndarray:
        return mask_bits(masks, self.m)

    def get(self, h: int, sigma: int) -> float:
        return self.cache[(h, sigma)]

    def known(self, items: Iterable[Tuple[int, int]]) -> bool:
        """Whether every (h, sigma) is in the memo."""
        return all(it in self.cache for it in items)

    def _size(self, n: int, deadline: Optional[float]) -> int:
        """The batch size for n pending values: the smallest that holds them, unless it is not
        compiled yet and compiling it would pass the deadline (then a compiled one)."""
        sizes = self.sizes
        want = next(s for s in sizes if s >= n) if n <= sizes[-1] else sizes[-1]
        compile_s = self._compile_seconds()
        if deadline is None or self._compiled(want) or compile_s is None:
            return want
        if deadline - time.perf_counter() > 1.5 * compile_s:
            return want
        done = [s for s in sizes if self._compiled(s)]
        fits = [s for s in done if s >= n]
        return min(fits) if fits else (max(done) if done else want)

    def ensure(self, items: Iterable[Tuple[int, int]], deadline: Optional[float] = None,
               strict: bool = True) -> None:
        """Compute every (h, sigma) not yet known (h 0-based); with ``deadline`` (a
        time.perf_counter() value) raise :class:`DeadlineReached` rather than start a batch
        that would end after it (``strict=False``: compute them all, in sizes already
        compiled once the deadline is near)."""
        todo = list({it for it in items if it not in self.cache})
        lo = 0
        while lo < len(todo):
            size = self._size(len(todo) - lo, deadline)
            if strict and deadline is not None \
                    and time.perf_counter() + self.run_seconds.get(size, 0.0) > deadline:
                raise DeadlineReached()
            part = todo[lo: lo + size]
            lo += len(part)
            hs = np.zeros(size, np.int64)
            hs[: len(part)] = [h for h, _ in part]
            masks = np.zeros((size, self.m))
            masks[: len(part)] = self._bits([s for _, s in part])
            first = not self._compiled(size)
            t0 = time.perf_counter()
            with CompileWatch() if first else _NO_WATCH as watch:
                vals = np.asarray(_stage_values(self.data, jnp.asarray(hs), jnp.asarray(masks)))[: len(part)]
            dt = time.perf_counter() - t0
            if first:
                # read from the persistent cache, a first call is fast; compiling another size
                # costs what JAX saved here (its recorded compile time)
                _COMPILED[(size, self._shapes)] = dt + watch.saved
                # the first call compiles: until a run is timed, scale another size's time
                known = [(k, t) for k, t in self.run_seconds.items() if t > 0]
                self.run_seconds[size] = known[0][1] * size / known[0][0] if known else 0.0
            else:
                self.run_seconds[size] = max(dt, 0.5 * self.run_seconds.get(size, 0.0))
            self.evaluations += len(part)
            for it, v in zip(part, vals):
                self.cache[it] = float(v)

    def values(self, items: List[Tuple[int, int]]) -> np.ndarray:
        self.ensure(items)
        return np.array([self.cache[it] for it in items])
