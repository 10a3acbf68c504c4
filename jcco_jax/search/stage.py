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
from collections import OrderedDict
from typing import Dict, Iterable, List, NamedTuple, Optional, Sequence, Tuple, Union

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import BLOCKED_MIN, RTOL, as_jax, block_size, blocks_of, elimination_panel, on_cpu, sym
from ..programs import CompileWatch, older_emitters_jit, register_cache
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


_basis = older_emitters_jit(no_sharing_basis)    # one run per search: compiled for a fast compile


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
    tables = as_jax(dict(fr=fr, fc=fc, fon=fon, comp=tab.comp, comp_on=tab.comp_on))   # no program per shape
    data = StageData(Sigma=Sigma, Lam=Lam, K=K, **tables)
    return float(const), data


def _component_mask(data: StageData, h, mask):
    """Slot mask (m,) of stage h -> component mask (n,) of Z_h."""
    n = data.Sigma.shape[-1]
    on = (mask[:, None] * data.comp_on[h]).reshape(-1)
    return jnp.zeros(n, on.dtype).at[data.comp[h].reshape(-1)].max(on)


def condition(S, comps, on, rtol: float = RTOL, d0=None):
    """S (n, n) conditioned on its components comps (q,) where on (q,) is 1, one scalar at a
    time (a pivot below ``rtol`` of its starting variance, 0 where rounding left that below
    0, is skipped: already known, exact for singular covariances); symmetric.  ``d0`` (n,): the starting variances (default S's
    diagonal; a matrix already conditioned on other components passes the variances it
    started from, so that the skip rule is the one-pass rule).  From n =
    :data:`~jcco_jax._numerics.BLOCKED_MIN` on the same pivots run in blocks
    (:func:`~jcco_jax._numerics.elimination_panel`)."""
    # a variance rounded below 0 is 0: the threshold never falls below _TINY (a known
    # component zeroed in a reduced record, its pivot exactly 0, passed it: a NaN matrix)
    d0 = jnp.maximum(jnp.diagonal(S) if d0 is None else d0, 0.0)
    if S.shape[0] >= BLOCKED_MIN:
        return _known_zeroed(_condition_blocked(S, comps, on, rtol, d0), d0, rtol)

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


def _condition_blocked(S, comps, on, rtol: float, d0):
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


def _unroll(data: StageData) -> bool:
    """Whether the oracle's programs unroll the stage problem's elimination: only for at most
    8 free entries (16 unrolled took 4.3-4.7 s to compile on a 2-core CPU, 1.6-1.9 s rolled,
    the same run time)."""
    return data.fr.shape[-1] <= 8


def _stage_value_at(data: StageData, h, mask, rtol: float = RTOL):
    """f_h(mask): Sigma_h conditioned on the shared slots (:func:`conditioned_sigma`), then
    the stage problem solved (psd_solve)."""
    C = conditioned_sigma(data, h, mask, rtol)
    return stage_value(C, data.Lam[h], data.K[h], data.fr[h], data.fc[h], data.fon[h], rtol, _unroll(data))


def stage_values(data: StageData, h, mask):
    """f_h for a batch: h (B,) int stage indices (0-based: stage h+1), mask (B, m) 0/1 over
    the slots of that stage; returns (B,).  Pure and jittable (vmapped over the batch)."""
    return jax.vmap(lambda hh, mm: _stage_value_at(data, hh, mm))(h, mask)


_stage_values = jax.jit(stage_values)


def _reduced_value(data: StageData, h, C, d0, pos, on, fcR, rtol: float = RTOL):
    """f_h from a reduced covariance: C (r, r) is Sigma_h conditioned on a fixed slot set
    G, restricted to the state, the free columns and the components of the variable slots;
    d0 (r,) Sigma_h's variances there; the variable components at positions pos (q,) are
    conditioned on where on (q,) is 1; fcR (n_q,) the free columns' positions in C."""
    S = condition(C, pos, on, rtol, d0=d0)
    return stage_value(S, data.Lam[h], data.K[h], data.fr[h], fcR, data.fon[h], rtol, _unroll(data))


@jax.jit
def _precision(S):
    """inv(S) for S (n, n) positive definite, by its Cholesky factor (NaN where S is not)."""
    n = S.shape[0]
    L = jnp.linalg.cholesky(S)
    Li = jax.scipy.linalg.solve_triangular(L, jnp.eye(n, dtype=S.dtype), lower=True)
    return Li.T @ Li


#: Components left unshared at most in a set :meth:`StageOracle.estimates` computes.
_ESTIMATE_MAX = 64
#: Estimates an oracle keeps (the most recent; about 40 MB at most): the dual tree's nodes
#: ask for nearly the same sets as their parents'.
_ESTIMATE_MEMO = 1 << 17


def _ones(x: int):
    """The positions of the set bits of ``x``, lowest first."""
    while x:
        low = x & -x
        yield low.bit_length() - 1
        x ^= low


_conditioned_batch = jax.jit(jax.vmap(conditioned_sigma, in_axes=(None, 0, 0)))
_reduced_values = jax.jit(jax.vmap(_reduced_value, in_axes=(None, 0, 0, 0, 0, 0, 0)))


#: The small problems' least padded size (each size is another compilation), and the
#: largest share of Z_h's components they may keep (past it the one-pass program is used).
REDUCED_MIN = 64
REDUCED_SHARE = 0.5


def _reduced_size(r: int) -> int:
    """The reduced covariances' padded size for r components: a power of two, at least
    :data:`REDUCED_MIN`."""
    return max(REDUCED_MIN, 1 << max(0, int(r - 1).bit_length()))


def _smaller(r: int, n: int) -> bool:
    """Whether a small problem of padded size r pays against Z_h's n components."""
    return r <= REDUCED_SHARE * n


class _Reduced:
    """One stage's reduced problem (docs/bounded.md, "Stage values of one-stage searches"):
    stage h with the slots ``base`` shared and the slots ``var`` variable.  ``idx``: the
    components kept (the state, the free columns, the variable slots' components; n pads),
    ``pos``/``bit``: per variable component its position in ``idx`` and its slot bit
    (padding: position 0, bit -1), ``fcR``: the free columns' positions; ``C`` (r, r) is
    Sigma_h conditioned on base there (None until computed)."""

    __slots__ = ("h", "base", "var", "idx", "d0", "pos", "bit", "fcR", "C", "full")

    def __init__(self, data_np, h: int, base: int, var: int, n: int, dx: int):
        comp, comp_on, fc, fon = (x[h] for x in data_np[:4])
        diag = data_np[4][h]
        keep = list(range(dx))
        at = {k: k for k in keep}
        for c, o in zip(fc, fon):
            if o > 0 and int(c) not in at:
                at[int(c)] = len(keep)
                keep.append(int(c))
        pos, bit = [], []
        b, rest = 0, var
        while rest:
            if rest & 1:
                for k, o in zip(comp[b], comp_on[b]):
                    if o > 0:
                        if int(k) not in at:
                            at[int(k)] = len(keep)
                            keep.append(int(k))
                        pos.append(at[int(k)])
                        bit.append(b)
            rest >>= 1
            b += 1
        r = _reduced_size(max(len(keep), len(pos)))
        self.h, self.base, self.var = h, base, var
        self.idx = np.array(keep + [n] * (r - len(keep)), np.int64)
        self.d0 = np.concatenate([diag[keep], np.zeros(r - len(keep))])
        self.pos = np.array(pos + [0] * (r - len(pos)), np.int64)
        self.bit = np.array(bit + [-1] * (r - len(pos)), np.int64)
        self.fcR = np.array([at[int(c)] if o > 0 else 0 for c, o in zip(fc, fon)], np.int64)
        self.C = None
        self.full = False                     # every variable component conditioned on (a sparse set)

    @property
    def r(self) -> int:
        return len(self.idx)

    def on(self, sigmas: Sequence[int], m: int) -> np.ndarray:
        """Per set sigma (base <= sigma <= base + var), 0/1 over the variable components."""
        if self.full:
            return np.broadcast_to((self.bit >= 0).astype(np.float64), (len(sigmas), len(self.bit)))
        bits = mask_bits(sigmas, m + 1)                 # column m: 0, for the padding's bit -1
        return bits[:, self.bit]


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


#: Bytes of reduced covariances (:meth:`StageOracle.view`) an oracle keeps at most (the
#: oldest dropped first): 1,024 of 64 x 64, 256 of 128 x 128.
_RECORD_BYTES = 32 * 2 ** 20
#: The reduced program's one batch size on the CPU (a batch of 64 at r = 64 takes about
#: 0.6 ms, one of 256 about 3 ms: the cost per value is flat from 64 on).
_REDUCED_CPU_SIZE = 64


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

    def __init__(self, data: StageData, m: int, program=None):
        self.data = data
        self.m = max(1, m)
        self.cache: Dict[Tuple[int, int], float] = {}
        self.evaluations = 0
        self._estimated: "OrderedDict[Tuple[int, int], float]" = OrderedDict()    # estimates only: they rank
        self.set_program(program)
        self._reduced: Dict[Tuple[int, int, int], Optional[_Reduced]] = {}    # (h, base, var) -> record
        self._reduced_bytes = 0
        self._reduced_seconds: Dict[tuple, Dict[int, float]] = {}    # (program, r) -> {size: run time}
        self._np = None
        self._small = None
        self._sig = None
        self._precision: Dict[int, Optional[tuple]] = {}    # h -> (J_h, slots, first, layout) or None

    def set_program(self, program) -> None:
        """Compute f_h with ``program`` from now on (None: :func:`stage_values`), forgetting
        every value the other one gave.  ``program(h (B,), masks (B, m)) -> (B,)``: another
        program for f_h (the structured one, docs/bounded.md)."""
        self.program = program
        self._shapes = tuple(x.shape for x in self.data) + (() if program is None else ("structured",))
        #: small problems where they are smaller (reduced records and sparse sets); False:
        #: every value by the one-pass program (the tests' reference); never with ``program``
        self.small = program is None
        #: the structured program holds O(n d_x) a value, not (n, n): its batches are not capped
        self.sizes = batch_sizes(self.data) if program is None else _SIZES
        self.cache.clear()
        self._estimated.clear()
        self.run_seconds: Dict[int, float] = {}          # size -> run time (recent, decaying max)

    def _data_np(self):
        if self._np is None:
            d = self.data
            self._np = (np.asarray(d.comp), np.asarray(d.comp_on), np.asarray(d.fc), np.asarray(d.fon),
                        np.diagonal(np.asarray(d.Sigma), axis1=-2, axis2=-1).copy())
        return self._np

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

    def _size(self, n: int, deadline: Optional[float], sizes=None, key=None) -> int:
        """The batch size for n pending values: the smallest that holds them, unless it is not
        compiled yet and compiling it would pass the deadline (then a compiled one).
        ``sizes``/``key(size)``: another program's sizes and compile key (default: this
        oracle's)."""
        sizes = self.sizes if sizes is None else sizes
        compiled = (lambda z: self._compiled(z)) if key is None else (lambda z: key(z) in _COMPILED)
        want = next(z for z in sizes if z >= n) if n <= sizes[-1] else sizes[-1]
        compile_s = self._compile_seconds()
        if deadline is None or compiled(want) or compile_s is None:
            return want
        if deadline - time.perf_counter() > 1.5 * compile_s:
            return want
        done = [z for z in sizes if compiled(z)]
        fits = [z for z in done if z >= n]
        return min(fits) if fits else (max(done) if done else want)

    def _batches(self, todo: list, deadline, strict: bool, sizes, key, seconds: Dict, run, store: bool = True) -> None:
        """Compute ``todo`` in padded batches: ``run(part, size)`` gives the values of a batch
        (``key(size)``: its compile key in :data:`_COMPILED`, ``seconds``: its run times by
        size), keeping to ``deadline`` as :meth:`ensure` does; ``store``: the values are
        stage values (counted, and kept in the memo)."""
        lo = 0
        while lo < len(todo):
            size = self._size(len(todo) - lo, deadline, sizes, key)
            if strict and deadline is not None \
                    and time.perf_counter() + seconds.get(size, 0.0) > deadline:
                raise DeadlineReached()
            part = todo[lo: lo + size]
            lo += len(part)
            first = key(size) not in _COMPILED
            t0 = time.perf_counter()
            with CompileWatch() if first else _NO_WATCH as watch:
                vals = run(part, size)
            dt = time.perf_counter() - t0
            if first:
                # read from the persistent cache, a first call is fast; compiling another size
                # costs what JAX saved here (its recorded compile time)
                _COMPILED[key(size)] = dt + watch.saved
                # the first call compiles: until a run is timed, scale another size's time
                known = [(k, t) for k, t in seconds.items() if t > 0]
                seconds[size] = known[0][1] * size / known[0][0] if known else 0.0
            else:
                seconds[size] = max(dt, 0.5 * seconds.get(size, 0.0))
            if store:
                self.evaluations += len(part)
                for it, v in zip(part, vals):
                    self.cache[it] = float(v)

    def _run(self, part, size):
        hs = np.zeros(size, np.int64)
        hs[: len(part)] = [h for h, _ in part]
        masks = np.zeros((size, self.m))
        masks[: len(part)] = self._bits([s for _, s in part])
        run = _stage_values if self.program is None else (lambda _, h, m: self.program(h, m))
        return np.asarray(run(self.data, hs, masks))[: len(part)]

    def ensure(self, items: Iterable[Tuple[int, int]], deadline: Optional[float] = None,
               strict: bool = True, reduced: Optional[Dict[int, Tuple[int, int]]] = None,
               near: Optional[Dict[int, int]] = None) -> None:
        """Compute every (h, sigma) not yet known (h 0-based); with ``deadline`` (a
        time.perf_counter() value) raise :class:`DeadlineReached` rather than start a batch
        that would end after it (``strict=False``: compute them all, in sizes already
        compiled once the deadline is near).  ``reduced``: {h: (base, var)}: the sets sigma of
        stage h with base <= sigma <= base + var are computed from Sigma_h conditioned on base
        once, restricted to what the stage problem and var's slots read (:meth:`view`).
        ``near``: {h: center}: the sets of stage h that add slots to center, or remove slots
        from it, but not both (a greedy's flips) are computed from small problems too, the
        slots in groups (:meth:`_near`)."""
        todo = list({it for it in items if it not in self.cache})
        if todo and self.small and near:
            work, todo = self._near(todo, near)
            self._ensure_records(work, deadline, strict)
        if todo and self.small:
            todo = self._ensure_reduced(todo, reduced, deadline, strict)
        self._batches(todo, deadline, strict, self.sizes, lambda z: (z, self._shapes), self.run_seconds, self._run)

    def view(self, reduced: Dict[int, Tuple[int, int]]) -> "OracleView":
        """This oracle for a search whose stage h sets all lie between base and base + var
        (``reduced``: {h: (base, var)}; docs/bounded.md, "Stage values of one-stage
        searches"): the same memo, its values computed from reduced covariances."""
        return OracleView(self, reduced)

    def _record(self, h: int, base: int, var: int) -> Optional[_Reduced]:
        """The reduced problem of stage h at (base, var), or None where it would not be
        smaller than Z_h."""
        key = (h, base, var)
        if key not in self._reduced:
            n, dx = self.data.Sigma.shape[-1], self.data.K.shape[-1]
            rec = _Reduced(self._data_np(), h, base, var, n, dx)
            if not _smaller(rec.r, n):
                rec = None
            self._reduced_bytes += 0 if rec is None else 8 * rec.r * rec.r
            while self._reduced and self._reduced_bytes > _RECORD_BYTES:    # the oldest first (one in use stays alive)
                old = self._reduced.pop(next(iter(self._reduced)))
                self._reduced_bytes -= 0 if old is None else 8 * old.r * old.r
            self._reduced[key] = rec
        return self._reduced[key]

    def reduced_record(self, h: int, base: int, var: int, deadline: Optional[float] = None):
        """Stage h's reduced problem for the sets between ``base`` and ``base + var``, its C
        computed (may raise DeadlineReached), or None where it would not be smaller than
        Z_h (:func:`.perspective.restricted_data` reads it)."""
        rec = self._record(h, base, var)
        if rec is not None and rec.C is None:
            self._restrict([rec], rec.r, deadline, True)
        return rec

    def _sizes_for(self, r: int) -> Tuple[int, ...]:
        """The reduced program's batch sizes at r components: off the CPU (16, 256); on it one
        size, :data:`_REDUCED_CPU_SIZE` within :data:`CPU_BATCH_BYTES` (one compilation)."""
        if not on_cpu(self.data.Sigma):
            return _SIZES
        per_item = 8 * (r * r + self.data.fr.shape[-1] ** 2)
        cap = 1 << max(0, int(np.floor(np.log2(max(1.0, CPU_BATCH_BYTES / per_item)))))
        return (min(_REDUCED_CPU_SIZE, cap),)

    def _ensure_reduced(self, todo, reduced, deadline, strict) -> list:
        """Compute the items of ``todo`` that a small problem covers: those a reduced record
        (``reduced``: {h: (base, var)}) holds, from its C (computed first), and those whose
        shared slots are few, from Sigma_h restricted to the state, the free columns and
        their components (:meth:`_sparse`); by padded size r.  Returns the others."""
        rest, work = [], []
        n = self.data.Sigma.shape[-1]
        for h, sg in todo:
            spec = reduced.get(h) if reduced else None
            if spec is not None:
                base, var = spec
                if sg & base == base and not sg & ~(base | var):
                    rec = self._record(h, base, var)
                    if rec is not None:
                        work.append((rec, (h, sg)))
                        continue
            sparse = self._sparse(h, sg, n)
            if sparse is not None:
                work.append((sparse, (h, sg)))
            else:
                rest.append((h, sg))
        self._ensure_records(work, deadline, strict)
        return rest

    def _ensure_records(self, work, deadline, strict) -> None:
        """Compute each (record, item) of ``work`` from its record's C (computed first), by
        padded size r."""
        groups: Dict[int, list] = {}
        for rec, it in work:
            groups.setdefault(rec.r, []).append((rec, it))
        for r, part in sorted(groups.items()):
            recs = list({id(rec): rec for rec, _ in part if rec.C is None}.values())
            if recs:
                self._restrict(recs, r, deadline, strict)
            owner = {it: rec for rec, it in part}
            self._batches(list(owner), deadline, strict, self._sizes_for(r),
                          lambda z, r=r: ("reduced", r, z, self._shapes),
                          self._reduced_seconds.setdefault(("reduced", r), {}), self._reduced_run(owner, r))

    def _near(self, todo, near: Dict[int, int]):
        """(work, rest): the items of ``todo`` that differ from their stage's center
        (``near``: {h: center}) by added slots only or removed slots only, each with the
        small problem that holds it, and the others.  Per stage and direction the slots
        flipped are cut into groups G of as many slots as the padded size of one slot's
        problem holds (:func:`_reduced_size`); an item adding slots of G is between center
        and center + G (the record's base center, var G), one removing them between
        center - G and center (base center - G, var G): one conditioning a group instead of
        one a set.  Stages where even one slot's problem is not smaller than Z_h are left
        to the rest.  The records are not kept (a greedy's centers move every round)."""
        n, dx = self.data.Sigma.shape[-1], self.data.K.shape[-1]
        nf, d, _ = self._layout()
        flips, rest, bits = [], [], {}
        for h, sg in todo:
            c = near.get(h)
            add, rem = (sg & ~c, c & ~sg) if c is not None else (0, 0)
            if (add == 0) == (rem == 0) or not _smaller(_reduced_size(dx + nf[h] + d), n):
                rest.append((h, sg))
                continue
            flips.append((h, sg, add > 0, add | rem))
            bits[(h, add > 0)] = bits.get((h, add > 0), 0) | add | rem
        group_of = {}                                   # (h, adding, slot) -> its group's record or None
        for (h, adding), flipped in bits.items():
            per = max(1, (_reduced_size(dx + nf[h] + d) - dx - nf[h]) // d)
            order = list(_ones(flipped))
            for lo in range(0, len(order), per):
                G = sum(1 << b for b in order[lo: lo + per])
                rec = _Reduced(self._data_np(), h, near[h] if adding else near[h] & ~G, G, n, dx)
                rec = rec if _smaller(rec.r, n) else None
                group_of.update({(h, adding, b): rec for b in order[lo: lo + per]})
        work = []
        for h, sg, adding, flipped in flips:
            recs = {id(group_of[(h, adding, b)]): group_of[(h, adding, b)] for b in _ones(flipped)}
            rec = next(iter(recs.values()))
            if len(recs) == 1 and rec is not None:
                work.append((rec, (h, sg)))
            else:
                rest.append((h, sg))
        return work, rest

    def _layout(self):
        """(per stage the free columns' count, components a slot at most, d_x): what a small
        problem's size is made of."""
        if self._small is None:
            comp_on, fc, fon = self._data_np()[1:4]
            nf = [len({int(c) for c, o in zip(fc[k], fon[k]) if o > 0}) for k in range(len(fc))]
            self._small = (nf, int(comp_on.shape[-1]), self.data.K.shape[-1])
        return self._small

    def _sparse(self, h: int, sg: int, n: int) -> Optional[_Reduced]:
        """f_h(sg) as a small problem where sg shares few slots: a record with base 0 and
        var sg (every variable component conditioned on), C = Sigma_h restricted; None where
        its padded size would exceed half of Z_h's."""
        nf, d, dx = self._layout()
        if not _smaller(_reduced_size(dx + nf[h] + d * bin(sg).count("1")), n):
            return None
        rec = _Reduced(self._data_np(), h, 0, sg, n, dx)
        if not _smaller(rec.r, n):
            return None
        rec.C = self._sigma_np(h)[np.ix_(rec.idx, rec.idx)]
        rec.full = True
        return rec

    def estimates(self, items: Iterable[Tuple[int, int]], deadline: Optional[float] = None
                  ) -> Dict[Tuple[int, int], float]:
        """f_h(sigma) for sets sigma that share nearly every slot of stage h, from the
        precision J_h of Z_h's components: Cov(Z_h | sigma) is 0 but on U, the components of
        no slot of sigma (the state among them), where it is inv(J_h restricted to U); one
        small inverse and one small stage problem a set.  Exact in exact arithmetic where
        Sigma_h is positive definite; its rounding grows with Sigma_h's condition, so these
        values only rank (the window dual's support, the dual tree's branching estimates)
        and are never stored in the values' memo nor used in a bound (the oracle keeps the
        last :data:`_ESTIMATE_MEMO` apart: a dual tree's child asks for its parent's sets).  The items it leaves out
        (Sigma_h not positive definite, U above :data:`_ESTIMATE_MAX` components, or Z_h too
        small to gain) are for :meth:`ensure`.  May raise DeadlineReached."""
        n = self.data.Sigma.shape[-1]
        memo = self._estimated
        out: Dict[Tuple[int, int], float] = {}
        groups: Dict[Tuple[int, int], list] = {}
        for h, sg in dict.fromkeys(items):
            if (h, sg) in memo:
                memo.move_to_end((h, sg))
                out[(h, sg)] = memo[(h, sg)]
                continue
            st = self._precision_of(h, n, deadline)
            if st is None:
                continue
            J, slot_comps, first, layout = st
            U = list(first)
            for b in _ones(sum(1 << b for b in slot_comps) & ~sg):
                U += slot_comps[b]
            if len(U) > _ESTIMATE_MAX:
                continue
            groups.setdefault((layout.r, max(8, 1 << max(0, len(U) - 1).bit_length())), []).append((h, sg, U))
        for (r, a), work in groups.items():
            at_key = {(h, sg): U for h, sg, U in work}

            def run(part, size, at_key=at_key, r=r, a=a):
                lay = [self._precision[k[0]][3] for k in part] + [self._precision[part[0][0]][3]] * (size - len(part))
                vals = np.asarray(_reduced_values(
                    self.data, np.array([k[0] for k in part] + [part[0][0]] * (size - len(part)), np.int64),
                    self._estimate_covariances(part, at_key, size, r, a), np.stack([x.d0 for x in lay]),
                    np.stack([x.pos for x in lay]), np.zeros((size, r)), np.stack([x.fcR for x in lay])))[: len(part)]
                for k, v in zip(part, vals):
                    out[k] = memo[k] = float(v)
                while len(memo) > _ESTIMATE_MEMO:
                    memo.popitem(last=False)
                return vals

            self._batches(list(at_key), deadline, True, self._sizes_for(r), lambda z, r=r: ("reduced", r, z, self._shapes),
                          self._reduced_seconds.setdefault(("reduced", r), {}), run, store=False)
        return out

    def _estimate_covariances(self, part, at_key, size: int, r: int, a: int) -> np.ndarray:
        """(size, r, r): per set of ``part`` (U = ``at_key[set]``, at most a components),
        inv(J_h restricted to U) on its stage's layout (zero off U and on the padding)."""
        M = np.broadcast_to(np.eye(a), (size, a, a)).copy()
        Rmap = np.full((size, r), a, np.int64)
        for row, (h, sg) in enumerate(part):
            U = at_key[(h, sg)]
            J, _, _, layout = self._precision[h]
            M[row, : len(U), : len(U)] = J[np.ix_(U, U)]
            where = np.full(J.shape[0] + 1, a, np.int64)          # component -> its place in U (a: none)
            where[U] = np.arange(len(U))
            Rmap[row] = where[layout.idx]                          # idx pads with n: none
        cov = np.linalg.inv(M)
        covp = np.zeros((size, a + 1, a + 1))
        covp[:, :a, :a] = 0.5 * (cov + np.swapaxes(cov, 1, 2))
        return covp[np.arange(size)[:, None, None], Rmap[:, :, None], Rmap[:, None, :]]

    def _precision_of(self, h: int, n: int, deadline):
        """Stage h's (J_h on the host, {slot: its components}, the state and the components
        of no slot, the layout of the state and the free columns), or None where Sigma_h is
        not positive definite on its components or the layout is not smaller than Z_h."""
        if h not in self._precision:
            comp, comp_on = self._data_np()[:2]
            dx = self.data.K.shape[-1]
            layout = _Reduced(self._data_np(), h, 0, 0, n, dx)
            if not _smaller(layout.r, n):
                self._precision[h] = None
                return None
            slot_comps = {b: [int(k) for k, o in zip(comp[h][b], comp_on[h][b]) if o > 0] for b in range(self.m)}
            slot_comps = {b: ks for b, ks in slot_comps.items() if ks}
            in_slot = {k for ks in slot_comps.values() for k in ks}
            real = set(range(dx)) | in_slot
            first = list(range(dx)) + [k for k in sorted(real) if k >= dx and k not in in_slot]
            pad = [k for k in range(n) if k not in real]        # identity there: J is that of the real part
            if deadline is not None and time.perf_counter() > deadline:
                raise DeadlineReached()
            S = self._sigma_np(h)[:n, :n].copy()
            S[pad, :] = 0.0
            S[:, pad] = 0.0
            S[pad, pad] = 1.0
            J = np.asarray(_precision(S))
            self._precision[h] = (J, slot_comps, first, layout) if np.all(np.isfinite(J)) else None
        return self._precision[h]

    def _sigma_np(self, h: int) -> np.ndarray:
        """Sigma_h on the host with a zero row and column at index n (padding)."""
        if self._sig is None:
            S = np.asarray(self.data.Sigma)
            self._sig = np.zeros((S.shape[0], S.shape[1] + 1, S.shape[2] + 1))
            self._sig[:, :-1, :-1] = S
        return self._sig[h]

    def _restrict(self, recs: List[_Reduced], r: int, deadline, strict) -> None:
        """Each record's C: Sigma_h conditioned on its base (as for a stage value), restricted
        to its components, in batches of this oracle's smallest size (the same deadline rules;
        not counted as values)."""
        n = self.data.Sigma.shape[-1]
        by_base: Dict[Tuple[int, int], List[_Reduced]] = {}
        for rec in recs:                               # records of one base: one conditioning
            by_base.setdefault((rec.h, rec.base), []).append(rec)

        def run(part, size):
            hs = np.zeros(size, np.int64)
            hs[: len(part)] = [h for h, _ in part]
            masks = np.zeros((size, self.m))
            masks[: len(part)] = self._bits([base for _, base in part])
            C = np.asarray(_conditioned_batch(self.data, hs, masks))
            pad = np.zeros((n + 1, n + 1))
            for key, c in zip(part, C):
                pad[:n, :n] = c
                for rec in by_base[key]:
                    rec.C = pad[np.ix_(rec.idx, rec.idx)]
            return None

        self._batches(list(by_base), deadline, strict, self.sizes[:1], lambda z: ("restrict", z, self._shapes),
                      self._reduced_seconds.setdefault(("restrict",), {}), run, store=False)

    def _reduced_run(self, owner, r: int):
        def run(part, size):
            hs = np.zeros(size, np.int64)
            C = np.zeros((size, r, r))
            d0 = np.zeros((size, r))
            pos = np.zeros((size, r), np.int64)
            on = np.zeros((size, r))
            fcR = np.zeros((size, self.data.fr.shape[-1]), np.int64)
            for k, it in enumerate(part):
                rec = owner[it]
                hs[k], C[k], d0[k] = rec.h, rec.C, rec.d0
                pos[k], fcR[k] = rec.pos, rec.fcR
            by_rec: Dict[int, List[int]] = {}
            for k, it in enumerate(part):
                by_rec.setdefault(id(owner[it]), []).append(k)
            for ks in by_rec.values():
                rec = owner[part[ks[0]]]
                on[ks] = rec.on([part[k][1] for k in ks], self.m)
            return np.asarray(_reduced_values(self.data, hs, C, d0, pos, on, fcR))[: len(part)]
        return run

    def values(self, items: List[Tuple[int, int]]) -> np.ndarray:
        self.ensure(items)
        return np.array([self.cache[it] for it in items])


class OracleView:
    """A :class:`StageOracle` seen by one search whose stage sets lie between a fixed base and
    base + var per stage (:meth:`StageOracle.view`): ``ensure`` computes them from reduced
    covariances; the memo, ``get`` and ``known`` are the oracle's."""

    def __init__(self, oracle: StageOracle, reduced: Dict[int, Tuple[int, int]]):
        self.oracle, self.reduced = oracle, dict(reduced)

    def ensure(self, items, deadline=None, strict: bool = True, near=None) -> None:
        """The oracle's :meth:`StageOracle.ensure` with this view's reduced problems (they
        hold the search's sets: ``near`` is not needed)."""
        self.oracle.ensure(items, deadline, strict, reduced=self.reduced)

    def get(self, h: int, sigma: int) -> float:
        return self.oracle.cache[(h, sigma)]

    def known(self, items) -> bool:
        return self.oracle.known(items)

    def values(self, items):
        self.ensure(items)
        return np.array([self.oracle.cache[it] for it in items])
