"""The perspective relaxation of a stage's sharing problem: a node bound from the team
problem's own structure (docs/bounded.md, "The perspective bound").

For a stage h, shared slots I and free slots F, with prices lambda_b >= 0, this computes a
*proven* lower bound on

    min over T in F of  f_h(I + T) + sum_{b in T} lambda_b.

f_h(I + T) is the minimum of the convex quadratic q(W) = E||K e_x + W e_z||^2_Lambda (e the
CIB error of Z_h after I is shared) over matrices W whose entries are the owners' own ones
and, for b in T, all of column b (sharing b lets every agent use it).  Part of q is a
separable PSD quadratic in each free column's *gated* entries (those only sharing allows):
nu_c w_g' S_c w_g, nu_c the part of component c's variance the state does not explain and
S_c the Schur complement of Lambda on the gated rows.  Replacing that part by its
perspective (divided by s_b in [0, 1], plus lambda_b s_b) gives a convex problem whose
minimum is at most the sharing problem's.  It is solved approximately by accelerated
proximal gradient (in the metric of those quadratics, so the proximal step is closed form),
and the bound is the *certificate* at the last iterate: by convexity, for any point y,

    min >= r(y) - <g, y> + sum_b min(0, lambda_b - g_b' M_b^{-1} g_b / 4),    g = grad r(y),

valid whether or not the iterations converged (r the smooth part with the owners' entries
minimised exactly).  Where it does not apply (Lambda singular, a free component without
noise) the bound is -inf and the caller keeps its monotonicity bound.

Shapes: H stages, n = n_Z, du controls, dx state, m slots, n_q own entries.
"""

from __future__ import annotations

import functools
import math
import time
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import RTOL, as_jax, on_cpu, psd_solve, sym, x64
from .latent import latent_bounds_jit
from .lowrank import LowRankData, LowRankOps, lowrank_ops, shared_components
from .stage import DeadlineReached, condition, mask_bits
from ..programs import CompileWatch, older_emitters_jit
from ..types import Arr, Float, Int

__all__ = ["restricted_data", "PerspectiveData", "perspective_data", "perspective_bounds", "PerspectiveOracle", "ITERATIONS",
           "stage_values_structured", "structured_values_jit"]

#: Most accelerated proximal-gradient iterations per bound (the certificate is valid at any).
ITERATIONS = 400
#: L-BFGS steps per latent-dual bound (over its smoothing levels; the bound is valid at any).
LATENT_ITERATIONS = 600
_BLOCK = 20
_POWER = 30
#: The step is 1 / (STEP_SAFETY x the power iteration's curvature estimate).
STEP_SAFETY = 1.2
_TINY = float(np.finfo(np.float64).tiny)


class PerspectiveData(NamedTuple):
    """Node-independent per-stage data (a pytree of arrays).

    Sigma (H, n, n), Lam (H, du, du), K (H, du, dx): as in :class:`.stage.StageData`.
    Lam_inv: (H, du, du) the inverse of Lambda_h (zeros where Lambda_h is not PD).
    lam_ok:  (H,) 1 where Lambda_h is PD (the bound applies).
    own:     (H, du, n) 1 on the owners' entries (row, Z component).
    col_slot:(H, n) int slot of each Z component (m for the state's and padding).
    fr, fc, fon: (H, n_q) the own entries as lists (for the exact own-entry solve).
    comp, comp_on: (H, m, d) the slots' components (for conditioning on I).
    nu0:     (H, n) t_h diag(N_h) + nu2_h, N_h = Cov(Z_h | X_h) with no slot shared, t_h the
             least eigenvalue of N_h scaled to unit diagonal (0 on the state's and noise-free
             components) and nu2_h the part the state adds (:func:`_state_part`):
             Sigma_zz,h >= diag(nu0_h), and so is Sigma_zz,h conditioned on any shared slots.
    n0_diag: (H,) 1 where N_h is diagonal within 1e-9 (scaled; there t_h ~ 1 and nu0 is at
             least as strong as the per-node eigenvalue, see :func:`perspective_bounds`).
    lowrank: the stages' structured form (:mod:`.lowrank`), or None: the dense oracle.
             With it, Lam_inv is not formed (zeros) and nu0 is D~.
    var0:    (H, n) the variances the known-component rule is relative to, or None: Sigma's
             diagonal (:func:`restricted_data`'s Sigma is already conditioned, and keeps the
             variances it started from, as the stage oracle's reduced problems do).
    """

    Sigma: Float[Arr, "H n n"]
    Lam: Float[Arr, "H du du"]
    K: Float[Arr, "H du dx"]
    Lam_inv: Float[Arr, "H du du"]
    lam_ok: Float[Arr, "H"]
    own: Float[Arr, "H du n"]
    col_slot: Int[Arr, "H n"]
    fr: Int[Arr, "H nq"]
    fc: Int[Arr, "H nq"]
    fon: Float[Arr, "H nq"]
    comp: Int[Arr, "H m d"]
    comp_on: Float[Arr, "H m d"]
    nu0: Float[Arr, "H n"]
    n0_diag: Float[Arr, "H"]
    lowrank: Optional[LowRankData] = None
    var0: Optional[Float[Arr, "H n"]] = None


def _least_eigenvalue_below(w, xp=np):
    """A number at most the least eigenvalue of a unit-diagonal PSD matrix, from its computed
    eigenvalues ``w`` (ascending): the computed least one less the symmetric eigensolver's
    backward error (a few n eps times the largest), then a relative margin; clipped to [0, 1].
    (A relative margin alone is too small where the least eigenvalue is near rounding.)"""
    n = w.shape[-1]
    err = 8.0 * n * float(np.finfo(np.float64).eps) * xp.maximum(w[-1], 0.0)
    return xp.clip(w[0] - err, 0.0, 1.0) * (1.0 - 1e-9)


@functools.partial(jax.jit, static_argnums=1)
def _given_state(Sigma: Float[Arr, "H n n"], dx: int) -> Float[Arr, "H n n"]:
    """Each Sigma_h conditioned on its first dx components (the state's)."""
    return jax.vmap(lambda S: condition(S, jnp.arange(dx), jnp.ones(dx), RTOL))(Sigma)


def _dense_stage_parts(Sigma, Lam, dx: int, var0=None, state_part: bool = True):
    """(Lam_inv, lam_ok, nu0, n0_diag) of the dense oracle: Lambda_h's inverse where it is
    PD, and the separable part's variances t_h diag(N_h) plus the part the state adds
    (:func:`_state_part`; ``state_part=False``: without it), every stage's N_h in one vmapped
    call (one compilation whatever H; an eigenvalue per bound cost as much as the rest of a
    warm-started bound's setup).  ``var0`` (H, n): the variances the known-component rule is
    relative to (default: Sigma's diagonal)."""
    H, n, du = Sigma.shape[0], Sigma.shape[-1], Lam.shape[-1]
    var0 = np.stack([np.diagonal(S) for S in Sigma]) if var0 is None else var0
    Lam_inv, lam_ok = np.zeros_like(Lam), np.zeros(H)
    nu0, n0_diag = np.zeros((H, n)), np.ones(H)
    N_all = np.asarray(_given_state(np.asarray(Sigma), dx))
    for h in range(H):
        N = N_all[h]
        dN = np.diagonal(N)
        real = dN > RTOL * np.maximum(var0[h], _TINY) + _TINY
        real[:dx] = False
        if real.any():
            sd = np.sqrt(dN[real])
            Nn = N[np.ix_(real, real)] / sd[:, None] / sd[None, :]
            t = _least_eigenvalue_below(np.linalg.eigvalsh(0.5 * (Nn + Nn.T)), xp=np)
            nu0[h, real] = t * dN[real]
            n0_diag[h] = float(np.max(np.abs(Nn - np.diag(np.diagonal(Nn))), initial=0.0) <= 1e-9)
        if real.any() and state_part:
            S = np.asarray(Sigma[h])
            zs = np.diagonal(S) > RTOL * np.maximum(var0[h], _TINY) + _TINY      # the Z components with variance
            zs[:dx] = False
            nu0[h, zs] += _state_part(S[np.ix_(zs, zs)], nu0[h, zs]) * real[zs]
        w, V = np.linalg.eigh(0.5 * (Lam[h] + Lam[h].T))
        if w.size and w[0] > 1e-10 * max(w[-1], _TINY):
            Lam_inv[h] = (V / w) @ V.T
            lam_ok[h] = 1.0
    return Lam_inv, lam_ok, nu0, n0_diag


def _state_part(Szz, nu):
    """The separable part the state adds: nu2 (k,) >= 0 with Szz >= diag(nu + nu2), given
    Szz (k, k) the covariance of the Z components with variance (the state *not* conditioned
    on: the Hessian of q is Sigma_zz x Lambda) and nu (k,) with N >= diag(nu), N = Szz given
    the state, so that M = Szz - diag(nu) >= Szz - N >= 0: nu2 = t2 diag(M), t2 the least
    eigenvalue of M scaled to unit diagonal (0 where the state's part of Szz is singular on
    these components, e.g. where they outnumber the state's dimensions, or observations sum
    to a function of the noise alone).  The scaling's diagonal is raised by 1e-12 of Szz's
    (M >= t2 (diag M + that) >= t2 diag M) and t2 lowered by the rounding of M's diagonal
    in those units."""
    M = 0.5 * (Szz + Szz.T) - np.diag(nu)
    dS, dM0 = np.maximum(np.diagonal(Szz), _TINY), np.maximum(np.diagonal(M), 0.0)
    dM = dM0 + 1e-12 * dS
    sd = np.sqrt(dM)
    t2 = _least_eigenvalue_below(np.linalg.eigvalsh(M / sd[:, None] / sd[None, :]), xp=np)
    t2 = max(0.0, t2 - 8.0 * float(np.finfo(np.float64).eps) * float(np.max(dS / dM)))
    return t2 * dM0


def _acting_controls(Lam, K, fr, fon):
    """The stage problems restricted to the control rows that act: a row c with
    Lambda_h[c, c'] = 0 for every c' != c and K_h[c] = 0 (exact zeros: a control with no
    effect, B_h[:, c] = 0, as under a single controller or turns) that owns no entry of the
    stage data (they are kept per agent, :func:`..core.team.active_entries`) adds
    E|W_c e_z|^2 Lambda_cc >= 0 to q, so its entries are 0 at the optimum of every pattern
    and of the relaxation, and leaving them out changes neither (docs/bounded.md, "The
    perspective bound in the one-stage searches").  Returns (Lam (H, du', du'), K (H, du',
    dx), fr (H, n_q)) on the acting rows, du' their most over the stages, padded with rows
    of Lambda 1 and K 0 that own nothing; the own entries' rows renumbered."""
    H, du = Lam.shape[0], Lam.shape[-1]
    off = Lam - np.eye(du)[None] * Lam
    # a row that owns an entry is kept (its entries are 0 at the optimum, but the own-entry
    # lists are the stage data's, per agent: team.active_entries keeps an agent's entries
    # when any of its rows acts)
    owns = [np.isin(np.arange(du), fr[h][fon[h] > 0]) for h in range(H)]
    acts = [np.nonzero(np.any(off[h] != 0, axis=1) | np.any(K[h] != 0, axis=1) | owns[h])[0] for h in range(H)]
    d = max(1, max(len(a) for a in acts))
    if d == du:
        return Lam, K, fr
    Lr, Kr, frr = np.tile(np.eye(d), (H, 1, 1)), np.zeros((H, d, K.shape[-1])), np.zeros_like(fr)
    for h, a in enumerate(acts):
        k = len(a)
        Lr[h, :k, :k] = Lam[h][np.ix_(a, a)]
        Kr[h, :k] = K[h][a]
        pos = np.full(du, -1)
        pos[a] = np.arange(k)
        frr[h] = np.where(fon[h] > 0, pos[fr[h]], 0)          # a row that owns an entry is kept
    return Lr, Kr, frr


@x64
def perspective_data(stage, lowrank: Optional[LowRankData] = None) -> PerspectiveData:
    """Build the node-independent data from a :class:`.stage.StageData` (host side);
    ``lowrank`` (:func:`.lowrank.lowrank_data` of the same stages): use the structured
    operators, and skip the dense O(n^3) per-stage work."""
    Sigma, Lam, K = (np.asarray(x) for x in (stage.Sigma, stage.Lam, stage.K))
    fr, fc, fon = (np.asarray(x) for x in (stage.fr, stage.fc, stage.fon))
    comp, comp_on = np.asarray(stage.comp), np.asarray(stage.comp_on)
    if lowrank is None:
        Lam, K, fr = _acting_controls(Lam, K, fr, fon)
    H, n = Sigma.shape[0], Sigma.shape[-1]
    du, m = Lam.shape[-1], comp.shape[1]
    if lowrank is None:
        Lam_inv, lam_ok, nu0, n0_diag = _dense_stage_parts(Sigma, Lam, K.shape[-1])
    else:       # Lambda~ is PD by construction (Q2~'s blocks checked); N~ = D~ is diagonal
        Lam_inv, lam_ok = np.zeros((H, 1, 1)), np.ones(H)
        nu0, n0_diag = np.asarray(lowrank.d), np.ones(H)
    own = np.zeros((H, du, n))
    col_slot = np.full((H, n), m, np.int64)
    for h in range(H):
        on = fon[h] > 0
        own[h, fr[h][on], fc[h][on]] = 1.0
        real = comp_on[h] > 0
        col_slot[h, comp[h][real]] = np.nonzero(real)[0]
    arrays = dict(Sigma=Sigma, Lam=Lam, K=K, Lam_inv=Lam_inv, lam_ok=lam_ok, own=own, col_slot=col_slot,
                  fr=fr, fc=fc, fon=fon, comp=comp, comp_on=comp_on, nu0=nu0, n0_diag=n0_diag)
    return PerspectiveData(**as_jax(arrays), lowrank=lowrank)


def restricted_data(data: PerspectiveData, h: int, rec) -> PerspectiveData:
    """The dense data of a one-stage search of stage h on its reduced problem (docs/bounded.md,
    "The perspective bound in the one-stage searches"): ``rec`` the stage oracle's record of a
    base G and variable slots V, with ``idx`` (r,) the components kept (the state, the free
    columns, V's components), ``d0`` (r,) their variances, ``pos``/``bit`` V's components'
    positions and slots, ``fcR`` the free columns' positions, ``C`` (r, r) Sigma_h
    conditioned on G there.  Every bound of a node between G and G + V reads only C (the
    relaxation reads the conditioned covariance on the state, the free columns and the free
    slots' components), so the bounds are those of the full stage, at r components instead
    of n.  One stage (index 0), whatever h: one compiled program per r.  Host side."""
    if data.lowrank is not None or data.var0 is not None:
        raise ValueError("restricted_data: needs the full dense data")
    r, m, d = rec.C.shape[0], data.comp.shape[1], data.comp.shape[2]
    fr, fon = np.asarray(data.fr)[h], np.asarray(data.fon)[h]
    own, col_slot = np.zeros((data.Lam.shape[-1], r)), np.full(r, m, np.int64)
    comp, comp_on = np.zeros((m, d), np.int64), np.zeros((m, d))
    own[fr[fon > 0], rec.fcR[fon > 0]] = 1.0
    filled = np.zeros(m, np.int64)
    for p, b in zip(rec.pos, rec.bit):
        if b >= 0:
            col_slot[p] = b
            comp[b, filled[b]], comp_on[b, filled[b]] = p, 1.0
            filled[b] += 1
    Lam, K = np.asarray(data.Lam)[h][None], np.asarray(data.K)[h][None]
    Lam_inv, lam_ok, nu0, n0_diag = _dense_stage_parts(rec.C[None], Lam, K.shape[-1], rec.d0[None])
    arrays = dict(Sigma=rec.C, Lam=Lam[0], K=K[0], Lam_inv=Lam_inv[0], lam_ok=lam_ok[0], own=own,
                  col_slot=col_slot, fr=fr, fc=rec.fcR, fon=fon, comp=comp, comp_on=comp_on, nu0=nu0[0],
                  n0_diag=n0_diag[0], var0=rec.d0)
    return PerspectiveData(**as_jax({k: np.asarray(x)[None] for k, x in arrays.items()}))


class _DenseOps(NamedTuple):
    """One node's operators in dense form (the interface of :class:`.lowrank.LowRankOps`):
    Lambda_h (du, du), its inverse Li, Sigma_h conditioned on the shared slots Sig (n, n),
    the own entries fr, fc (nq,), the own entries' solution map X (nq, nq) and Lambda's
    columns of their rows LamR (du, nq)."""

    Lam: Float[Arr, "du du"]
    Li: Float[Arr, "du du"]
    Sig: Float[Arr, "n n"]
    fr: Int[Arr, "nq"]
    fc: Int[Arr, "nq"]
    X: Float[Arr, "nq nq"]
    LamR: Float[Arr, "du nq"]

    def lam(self, Y):
        return self.Lam @ Y

    def lam_inv(self, Y):
        return self.Li @ Y

    def sig(self, Y):
        return Y @ self.Sig

    def own_rhs(self, A):
        return jnp.sum(A[self.fr] * self.Sig[self.fc], axis=1)

    def own_solve(self, b):
        return self.X @ b

    def lam_own(self, u, n: int):
        return jnp.zeros((self.Lam.shape[0], n), u.dtype).at[:, self.fc].add(self.LamR * u[None, :])


class _Relaxation(NamedTuple):
    """One node's relaxed problem, the arrays its iterations read (du controls, n = n_Z,
    n_q own entries, m slots); ``ops`` multiplies by Lambda_h, its inverse and the node's
    conditioned Sigma_h, and solves for the own entries (dense or structured)."""

    ops: object                       # _DenseOps or LowRankOps
    Kpad: Float[Arr, "du n"]          # K_h, zero on the components past the state's
    fr: Int[Arr, "nq"]                # the own entries: rows,
    fc: Int[Arr, "nq"]                # Z columns,
    fon: Float[Arr, "nq"]             # 1 where real
    gated: Float[Arr, "du n"]         # 1 on the entries only sharing allows (free slots' columns)
    inv_nu: Float[Arr, "n"]           # 1 / nu_c (0 where nu_c = 0)
    col_slot: Int[Arr, "n"]           # slot of each component (m: none)
    price: Float[Arr, "m"]            # lambda_b
    free: Float[Arr, "m"]             # 1 on the free slots F
    root: Float[Arr, "m+1"]           # sqrt(lambda_b); 0 for the slot "none"


class _Apg(NamedTuple):
    """Accelerated proximal-gradient state: the iterate y and M y, the extrapolated point z
    and M z (each (du, n)), the momentum weight tk and the step tau (scalars)."""

    y: Float[Arr, "du n"]
    My: Float[Arr, "du n"]
    z: Float[Arr, "du n"]
    Mz: Float[Arr, "du n"]
    tk: Float[Arr, ""]
    tau: Float[Arr, ""]


class _Blocks(NamedTuple):
    """The block loop's state: iterations run k, the iterations' state, the best
    certificate so far and the relaxed objective at the iterate (scalars), and per slot
    the best bound with that slot shared (m,; :func:`_values`)."""

    k: Int[Arr, ""]
    apg: _Apg
    best: Float[Arr, ""]
    primal: Float[Arr, ""]
    inb: Float[Arr, "m"]


def _separable_nu(data: PerspectiveData, h, d0, Sig, slot_free, rtol: float, per_node_nu: bool):
    """nu (n,) on the free components, with Sigma_zz >= diag(nu) at the node (Sig (n, n),
    Sigma conditioned on I): the stage's nu0 (per_stage), or t diag(N), N the covariance of
    Z given the state and I and t its least eigenvalue at unit diagonal, where that is the
    larger in all (per_node); also N's diagonal dN (n,) and real (n,), where it is above
    rounding of the starting variances d0 (n,)."""
    n, dx = Sig.shape[0], data.K.shape[-1]
    N = condition(Sig, jnp.arange(dx), jnp.ones(dx), rtol)
    dN = jnp.diagonal(N)
    real = dN > rtol * jnp.maximum(d0, _TINY) + _TINY

    def per_stage(_):
        # the stage's nu0: Sigma_zz,0 >= diag(nu0) gives v' Sigma_zz v = min_w [v; w]'
        # Sigma_zz,0 [v; w] >= v' diag(nu0) v (w on I's components), no eigenvalue per node
        return jnp.where(slot_free & real, jnp.minimum(data.nu0[h], jnp.diagonal(Sig)), 0.0)

    def per_node(_):
        # t diag(N), t the least eigenvalue of N scaled to unit diagonal
        sd = jnp.where(real, jnp.sqrt(jnp.where(real, dN, 1.0)), 1.0)
        Nn = jnp.where(real[:, None] & real[None, :], N / sd[:, None] / sd[None, :], jnp.eye(n))
        t = _least_eigenvalue_below(jnp.linalg.eigvalsh(sym(Nn)), xp=jnp)
        node = jnp.where(slot_free & real, t * dN, 0.0)
        stage = per_stage(None)                   # either is valid: the larger in all
        return jnp.where(jnp.sum(stage) > jnp.sum(node), stage, node)

    if isinstance(per_node_nu, bool):             # static: one branch compiled
        return (per_node if per_node_nu else per_stage)(None), dN, real
    # traced (one program for both; not batched, so one branch runs)
    return jax.lax.cond(per_node_nu, per_node, per_stage, None), dN, real


def _applicable(data: PerspectiveData, h, slot_free, live, real, nu, dN):
    """Whether the bound applies (a bool scalar): Lambda PD, and every free component
    still uncertain after I (a column of W that matters) has a positive nu: a column
    without one (a noise-free observation) would be shared for free by the relaxation, and
    its certificate term is -inf."""
    return (data.lam_ok[h] > 0) & jnp.all(jnp.where(slot_free & live, real & (nu > 1e-12 * dN), True))


def _dense_parts(data: PerspectiveData, h, shared, slot_free, rtol: float, per_node_nu: bool):
    """(ops, nu, applicable) of the dense oracle at stage h."""
    Sig0, Lam = data.Sigma[h], data.Lam[h]
    fr, fc, fon = data.fr[h], data.fc[h], data.fon[h]
    d0 = jnp.diagonal(Sig0) if data.var0 is None else data.var0[h]
    Sig = condition(Sig0, data.comp[h].reshape(-1), (shared[:, None] * data.comp_on[h]).reshape(-1), rtol, d0=d0)
    nu, dN, real = _separable_nu(data, h, d0, Sig, slot_free, rtol, per_node_nu)
    live = jnp.diagonal(Sig) > rtol * jnp.maximum(d0, _TINY) + _TINY
    Hq = Lam[fr][:, fr] * (fon[:, None] * fon[None, :]) * Sig[fc][:, fc]
    X = psd_solve(Hq, jnp.eye(Hq.shape[0], dtype=Sig.dtype), rtol, unroll=False)  # solution map
    ops = _DenseOps(Lam=Lam, Li=data.Lam_inv[h], Sig=Sig, fr=fr, fc=fc, X=X, LamR=Lam[:, fr] * fon[None, :])
    return ops, nu, _applicable(data, h, slot_free, live, real, nu, dN)


def _lowrank_parts(data: PerspectiveData, h, shared, slot_free, rtol: float):
    """(ops, nu, applicable) of the structured oracle at stage h: N~ = D~ conditioned on
    the shared components is diagonal, so nu is its diagonal on the free components."""
    J = shared_components(data.col_slot[h], shared)
    known = rtol * jnp.maximum(data.lowrank.var[h], _TINY) + _TINY
    ops: LowRankOps = lowrank_ops(data.lowrank, h, J, known, data.fr[h], data.fc[h], data.fon[h])
    live = jnp.sum(ops.Gn * ops.Gn, axis=1) + ops.dn > known
    real = ops.dn > known
    nu = jnp.where(slot_free & real, ops.dn, 0.0)
    return ops, nu, _applicable(data, h, slot_free, live, real, nu, ops.dn)


def _relaxation(data: PerspectiveData, h, shared, free, price, rtol: float, per_node_nu: bool):
    """The node's :class:`_Relaxation` at stage h (a scalar) with shared, free (m,) 0/1 and
    price (m,); its nu (n,) (:func:`_separable_nu`); and whether the bound applies (a bool
    scalar)."""
    K, cs = data.K[h], data.col_slot[h]
    n, dx = data.Sigma.shape[-1], K.shape[1]
    slot_free = jnp.concatenate([free, jnp.zeros(1, free.dtype)])[cs] > 0          # (n,)
    if data.lowrank is None:
        ops, nu, applicable = _dense_parts(data, h, shared, slot_free, rtol, per_node_nu)
    else:
        ops, nu, applicable = _lowrank_parts(data, h, shared, slot_free, rtol)
    gated = (1.0 - data.own[h]) * slot_free[None, :]                               # (du, n)
    inv_nu = jnp.where(nu > 0, 1.0 / jnp.where(nu > 0, nu, 1.0), 0.0)
    Kpad = jnp.zeros((K.shape[0], n), K.dtype).at[:, :dx].set(K)
    root = jnp.sqrt(jnp.maximum(jnp.concatenate([price, jnp.zeros(1, price.dtype)]), 0.0))
    rx = _Relaxation(ops=ops, Kpad=Kpad, fr=data.fr[h], fc=data.fc[h], fon=data.fon[h], gated=gated,
                     inv_nu=inv_nu, col_slot=cs, price=price, free=free, root=root)
    return rx, nu, applicable


def _q_grad(rx: _Relaxation, y):
    """q at y (du, n) with the own entries minimising it exactly, and its gradient (du, n)
    in the gated entries (envelope theorem: the own entries' gradient is 0 there): with
    A = Lambda (K + y), the own entries u solve their normal equations, then
    (A + Lambda U) Sigma, U the own entries placed in a (du, n) matrix."""
    ops, fr, fc, fon = rx.ops, rx.fr, rx.fc, rx.fon
    if isinstance(ops, LowRankOps):
        return ops.q_grad(rx.Kpad, y, rx.gated)
    n = y.shape[1]
    A = ops.lam(rx.Kpad + y)
    b = ops.own_rhs(A) * fon                                                  # own entries' gradient / 2
    u = -ops.own_solve(b) * fon
    LMS = ops.sig(A + ops.lam_own(u, n))                                      # Lambda M Sigma
    M = rx.Kpad + y + jnp.zeros_like(y).at[fr, fc].add(u)
    return jnp.vdot(LMS, M), rx.gated * (2.0 * LMS)


def _minv(rx: _Relaxation, g):
    """M^{-1} g per column of g (du, n): (1/nu_c) (Lambda^{-1})_gg g_g (the inverse of a
    Schur complement of Lambda is the block of Lambda^{-1})."""
    return rx.gated * rx.ops.lam_inv(rx.gated * g) * rx.inv_nu[None, :]


def _per_slot(rx: _Relaxation, a):
    """(du, n) -> per slot sums (m + 1,) of a's entries (the last: components of no slot)."""
    return jax.ops.segment_sum(jnp.sum(a, axis=0), rx.col_slot, num_segments=rx.price.shape[0] + 1)


def _first_step(rx: _Relaxation, L_start):
    """The first step tau (a scalar): 1 / (STEP_SAFETY x the curvature), the curvature
    L_start where it is > 0 (a parent's: a child's curvature is at most its parent's, with
    fewer free entries and a conditioned Sigma), else a power iteration's estimate of the
    largest eigenvalue of M^{-1} Hess r."""
    zero = jnp.zeros_like(rx.Kpad)
    _, G0 = _q_grad(rx, zero)

    def hess_q(v):                                             # M^{-1} (grad q(v) - grad q(0))
        return _minv(rx, _q_grad(rx, v)[1] - G0)

    def power(_, v):
        w = hess_q(v)
        return w / jnp.maximum(jnp.sqrt(jnp.sum(w * w)), _TINY)

    def estimate(count):
        # a loop whose trip count is a value, not a cond: under vmap a cond runs both
        # branches, and the power iteration is most of a warm-started bound's cost
        v = jax.lax.fori_loop(0, count, power, rx.gated / jnp.maximum(jnp.sqrt(jnp.sum(rx.gated)), 1.0))
        lam_a = jnp.sqrt(jnp.sum(hess_q(v) ** 2))              # largest eigenvalue of M^{-1} Hess q
        return jnp.maximum(lam_a - 2.0, 1e-3 * lam_a)          # of M^{-1} Hess r, Hess r = Hess q - 2 M

    warm = L_start > 0
    L = jnp.where(warm, L_start / STEP_SAFETY, estimate(jnp.where(warm, 0, _POWER)))   # L_start: 1 / its step
    return 1.0 / jnp.maximum(STEP_SAFETY * L, 1e-300)


def _prox(rx: _Relaxation, y, My, tau):
    """The radial proximal step of phi(||y_b||_M^2) per slot on (y, My) (each (du, n);
    phi(t) = 2 sqrt(lambda t) for t <= lambda, t + lambda beyond: the perspective minimised
    over s_b in [0, 1])."""
    a = rx.root
    rho = jnp.sqrt(jnp.maximum(_per_slot(rx, y * My), 0.0))
    small = rho <= a * (1.0 + 2.0 * tau)
    new = jnp.where(small, jnp.maximum(rho - 2.0 * tau * a, 0.0), rho / (1.0 + 2.0 * tau))
    scale = jnp.where(rho > 0, new / jnp.where(rho > 0, rho, 1.0), 0.0)[rx.col_slot][None, :]
    return y * scale, My * scale


def _apg_step(rx: _Relaxation, s: _Apg) -> _Apg:
    """One accelerated proximal-gradient iteration.  The iterates are pairs (y, My),
    M y = nu_c S_c y_c per column: every step is linear in y except the radial prox, which
    scales each slot's block, so My is carried along and S_c is never formed.  A gradient
    step in the metric M:
    y - tau M^{-1} (G - 2 M y) = (1 + 2 tau) y - tau M^{-1} G,   My -> (1 + 2 tau) My - tau G."""
    tau = s.tau
    _, G = _q_grad(rx, s.z)
    y1, My1 = _prox(rx, (1.0 + 2.0 * tau) * s.z - tau * _minv(rx, G), (1.0 + 2.0 * tau) * s.Mz - tau * G, tau)
    # adaptive restart (O'Donoghue and Candes): momentum off when it points uphill
    restart = jnp.sum((s.z - y1) * (My1 - s.My)) > 0.0
    tk = jnp.where(restart, 1.0, s.tk)
    t1 = 0.5 * (1.0 + jnp.sqrt(1.0 + 4.0 * tk * tk))
    c = (tk - 1.0) / t1
    return _Apg(y=y1, My=My1, z=y1 + c * (y1 - s.y), Mz=My1 + c * (My1 - s.My), tk=t1, tau=tau)


def _values(rx: _Relaxation, y, My):
    """(certificate, primal value, inb) at the point M^{-1} My (y, My (du, n); y recomputed
    from My, so the pair is consistent whatever rounding or a warm start did to it): a
    proven lower bound on the relaxation's minimum, and the relaxed objective there (an
    upper bound on that minimum); -inf and +inf where they are not finite (a diverged
    iterate).  inb (m,): for each free slot b, a proven lower bound on the node's schedules
    that share b: the relaxation with s_b = 1 has the term lambda_b - kappa_b / 4 in place
    of min(0, lambda_b - kappa_b / 4), so the certificate plus max(0, lambda_b - kappa_b / 4)
    (docs/bounded.md, "Bounds for the children"); -inf on the other slots."""
    free, price = rx.free, rx.price
    My = rx.gated * My
    y = _minv(rx, My)
    q, G = _q_grad(rx, y)
    r = q - jnp.sum(y * My)
    g = G - 2.0 * My                                       # grad r, r = q - y' M y
    kappa = _per_slot(rx, g * _minv(rx, g))[:-1]           # g_b' M_b^{-1} g_b per slot
    m_b = jnp.where(free > 0, jnp.minimum(0.0, price - kappa / 4.0), 0.0)
    t = jnp.maximum(_per_slot(rx, y * My)[:-1], 0.0)
    phi = jnp.where(t <= price, 2.0 * jnp.sqrt(jnp.maximum(price, 0.0) * t), t + price)
    cert = r - jnp.sum(g * y) + jnp.sum(m_b)
    primal = r + jnp.sum(jnp.where(free > 0, phi, 0.0))
    cert = jnp.where(jnp.isfinite(cert), cert, -jnp.inf)
    inb = jnp.where(free > 0, cert + jnp.maximum(0.0, price - kappa / 4.0), -jnp.inf)
    return cert, jnp.where(jnp.isfinite(primal), primal, jnp.inf), jnp.where(jnp.isfinite(inb), inb, -jnp.inf)


def _block(rx: _Relaxation, scale, s: _Blocks) -> _Blocks:
    """_BLOCK iterations; a block that raises the objective (a step too long for the
    curvature) is undone and the step quartered."""
    old = s.apg
    new = jax.lax.fori_loop(0, _BLOCK, lambda _, a: _apg_step(rx, a), old)
    cert, primal1, inb = _values(rx, new.y, new.My)
    ok = primal1 <= s.primal + 1e-12 * scale
    pick = lambda a, b: jnp.where(ok, a, b)  # noqa: E731
    apg = _Apg(y=pick(new.y, old.y), My=pick(new.My, old.My), z=pick(new.z, old.y), Mz=pick(new.Mz, old.My),
               tk=pick(new.tk, 1.0), tau=pick(old.tau, old.tau / 4.0))
    return _Blocks(k=s.k + _BLOCK, apg=apg, best=jnp.maximum(s.best, cert), primal=pick(primal1, s.primal),
                   inb=jnp.maximum(s.inb, inb))


def _start(rx: _Relaxation, nu, Sy_start, tau0, at_zero) -> _Blocks:
    """The block loop's first state: from S_c y_c of the parent's iterate (Sy_start (du, n),
    on this node's gated entries; S_c depends on the stage only), y from it (consistent by
    construction), or from 0 where that is better; ``at_zero`` the :func:`_values` at 0."""
    zero = jnp.zeros_like(rx.Kpad)
    Mys = nu[None, :] * rx.gated * Sy_start
    ys = _minv(rx, Mys)
    cert0, primal0, inb0 = at_zero
    cert1, primal1, inb1 = _values(rx, ys, Mys)
    use = primal1 < primal0
    y0 = jnp.where(use, ys, zero)
    My0 = jnp.where(use, Mys, zero)
    apg = _Apg(y=y0, My=My0, z=y0, Mz=My0, tk=jnp.ones((), rx.Kpad.dtype), tau=tau0)
    return _Blocks(k=jnp.zeros((), jnp.int32), apg=apg, best=jnp.maximum(cert0, cert1),
                   primal=jnp.minimum(primal0, primal1), inb=jnp.maximum(inb0, inb1))


def _one_bound(data: PerspectiveData, h, shared, free, price, target, floor, Sy_start, L_start,
               iterations: int, rtol: float, per_node_nu: bool = True):
    """The certified bound for one (stage, I, F, lambda): shared, free (m,) 0/1 masks over
    the slots of stage h, price (m,) >= 0; target, floor: scalars (iterate until the bound
    reaches target or the relaxed objective falls below floor); Sy_start (du, n), L_start
    (): a start (S_c y_c per column of a parent node's iterate y; S_c depends on the stage
    only; zeros: none) and a curvature (<= 0: estimate it).  Returns (bound, -inf where it
    does not apply; S_c y_c of the last iterate; curvature; inb (m,), per free slot a bound
    on the schedules that share it, -inf elsewhere and where the bound does not apply)."""
    rx, nu, applicable = _relaxation(data, h, shared, free, price, rtol, per_node_nu)
    tau0 = _first_step(rx, L_start)
    zero = jnp.zeros_like(rx.Kpad)
    at_zero = _values(rx, zero, zero)
    scale = jnp.maximum(jnp.abs(at_zero[1]), _TINY)

    def more(s: _Blocks):
        # blocks of iterations until the certificate reaches ``target`` (the node is pruned),
        # the relaxed objective falls below ``floor`` (it cannot be), the two meet, or the cap
        open_ = (s.best < target) & (s.primal >= floor) & (s.primal - s.best > 1e-9 * scale)
        return (s.k < iterations) & open_

    out = jax.lax.while_loop(more, lambda s: _block(rx, scale, s), _start(rx, nu, Sy_start, tau0, at_zero))
    ok = applicable & jnp.isfinite(out.best)
    bound = jnp.where(ok, out.best, -jnp.inf)
    return bound, out.apg.My * rx.inv_nu[None, :], 1.0 / out.apg.tau, jnp.where(ok, out.inb, -jnp.inf)


def perspective_bounds(data: PerspectiveData, h: Int[Arr, "B"], shared: Float[Arr, "B m"], free: Float[Arr, "B m"],
                       price: Float[Arr, "B m"], target: Float[Arr, "B"], floor: Float[Arr, "B"],
                       Sy_start: Float[Arr, "B du n"], L_start: Float[Arr, "B"],
                       iterations: int = ITERATIONS, rtol: float = RTOL, per_node_nu: bool = True):
    """Certified lower bounds of min_{T in F} f_h(I + T) + lambda(T) for a batch: h (B,)
    0-based stages, shared/free (B, m) 0/1 over that stage's slots, price (B, m) >= 0;
    each problem iterates (in blocks, up to ``iterations``) until its bound reaches
    ``target`` (B,), its relaxed objective falls below ``floor`` (B,), or the two meet
    (pass +inf and -inf to run to convergence); Sy_start (B, du, n) and L_start (B,) warm
    starts (zeros: none; any values give valid bounds).  ``per_node_nu``: the
    separable part's nu from the least eigenvalue of each node's N or the stage's ``nu0``,
    whichever is the larger in all (True), or the stage's ``nu0`` (False: no eigenvalue per
    node; at least as strong where N is diagonal; both valid); a Python bool compiles that branch alone, a traced bool (one for
    the batch) both, one of which runs.  Pure and jittable (vmapped).
    Returns (bounds (B,), -inf where the relaxation does not apply; S_c y_c of the last
    iterates (B, du, n); curvatures (B,), these two to warm-start children; inb (B, m), per
    free slot a bound on the problem's schedules that share it)."""
    return jax.vmap(lambda hh, s, f, p, t, fl, S0, L0: _one_bound(data, hh, s, f, p, t, fl, S0, L0,
                                                                  iterations, rtol, per_node_nu))(
        h, shared, free, price, target, floor, Sy_start, L_start)



def stage_values_structured(data: PerspectiveData, h: Int[Arr, "B"], mask: Float[Arr, "B m"]) -> Float[Arr, "B"]:
    """f_h for a batch from the structured operators (``data.lowrank`` not None): h (B,)
    0-based stages, mask (B, m) 0/1 the shared slots; with nothing free the stage problem is
    the own entries' least squares (:meth:`.lowrank.LowRankOps.own_value`),
    O((du + n_q) r^2) instead of the dense conditioning's O(n^3).  The stage costs of the
    structured problem (:mod:`.lowrank`): the problem's own where :func:`.lowrank.exact`.
    Pure and jittable (vmapped)."""
    def one(hh, mm):
        J = shared_components(data.col_slot[hh], mm)
        known = RTOL * jnp.maximum(data.lowrank.var[hh], _TINY) + _TINY     # no (n, n) gather
        ops = lowrank_ops(data.lowrank, hh, J, known, data.fr[hh], data.fc[hh], data.fon[hh])
        return ops.own_value(data.K[hh])
    return jax.vmap(one)(h, mask)


structured_values_jit = older_emitters_jit(stage_values_structured)    # programs.OLDER_EMITTERS: faster


#: the oracle's program: ``per_node_nu`` traced (a bool array), so that the views whose N is
#: diagonal and those whose N is not share one program per shape (docs/bounded.md); the older
#: emitters compile it faster and it runs faster (programs.OLDER_EMITTERS)
_bounds_jit = older_emitters_jit(perspective_bounds, static_argnums=(9,), static_argnames=("iterations",))
_SIZES = (4, 16)
#: On the CPU one size, 4: a vmapped batch iterates until its slowest problem converges, and
#: each size is another compilation, which a CPU's few lanes do not repay (docs/bounded.md).
_CPU_SIZES = (4,)
#: The structured operators on the CPU: one problem a call.  Their lanes cost in proportion
#: (memory-bound passes, nothing shared between lanes), so a batch only adds its padding
#: and its slowest lane's iterations (docs/bounded.md).
_CPU_STRUCTURED_SIZES = (1,)


def batch_sizes(data: PerspectiveData):
    """The oracle's batch sizes: :data:`_CPU_SIZES` (:data:`_CPU_STRUCTURED_SIZES` with the
    structured operators) where the data are on the CPU, else (4, 16)."""
    if not on_cpu(data.Sigma):
        return _SIZES
    return _CPU_SIZES if data.lowrank is None else _CPU_STRUCTURED_SIZES


class _Batch(NamedTuple):
    """One padded batch of B problems, the arguments of :func:`perspective_bounds` after
    ``data`` (host arrays): h (B,), shared, free, price (B, m), target, floor (B,),
    start (B, du, n) the parents' S_c y_c (with the latent dual: their Gamma (B, du, r)),
    L_start (B,)."""

    h: np.ndarray
    shared: np.ndarray
    free: np.ndarray
    price: np.ndarray
    target: np.ndarray
    floor: np.ndarray
    start: np.ndarray
    L_start: np.ndarray


class PerspectiveOracle:
    """Host-side memo of perspective bounds, keyed by (stage, shared bits, free bits,
    prices of the free slots); computed in padded batches of fixed sizes, one compiled
    program per size.  The last iterates of recent problems are kept (at most
    ``warm_bytes``) to start their children's.  With the structured form (``data.lowrank``)
    and ``latent`` not False the bounds come from the latent dual (:mod:`.latent`: the same
    relaxation, du r variables, O(n) an evaluation), else from the accelerated proximal
    gradient.  With a deadline, :meth:`ensure` starts no
    batch (and no compilation) that its measured times say would end past it, and raises
    :class:`.stage.DeadlineReached` instead: a compiled size's runs (less any compilation
    inside them), else the first runs seen, compilation included."""

    def __init__(self, data: PerspectiveData, m: int, iterations: int = ITERATIONS, warm_bytes: float = 256e6,
                 latent: Optional[bool] = None):
        from collections import OrderedDict
        self.data, self.m, self.iterations = data, max(1, m), iterations
        self.cache = {}
        self.evaluations = 0
        self.seconds = {}              # size -> last run time (a first run's less its compilation)
        self.first_seconds = {}        # size -> its first run, compilation included
        self.latent = data.lowrank is not None and latent is not False     # None: wherever it applies
        du = data.own.shape[1]
        self._shape = (du, data.lowrank.F.shape[-1]) if self.latent else tuple(data.own.shape[1:])
        self.sizes = batch_sizes(data)
        # the per-node eigenvalue only where some stage's N is not diagonal (there it is the
        # stronger bound; where every N is, the stage's nu0 is the same and costs nothing)
        self.per_node_nu = not bool(np.all(np.asarray(data.n0_diag) > 0))
        self._warm = OrderedDict()
        self._warm_max = max(1, int(warm_bytes // (8 * max(1, int(np.prod(self._shape))))))
        self._inb = OrderedDict()                  # key -> (m,) bounds with each free slot shared
        self._inb_max = max(1, int(64e6 // (8 * self.m)))
        self._root, self._span = self, None        # a view (:meth:`restricted`): its oracle, (stage, G, V)
        self._view_seconds = {}                    # per reduced size: the views' batch times

    def restricted(self, recs):
        """This oracle as one-stage searches on reduced problems see it (``recs``: (stage,
        the stage oracle's reduced record or None) pairs; :func:`restricted_data`): the keys
        of those stages between the record's base G and G + V are computed at r components
        instead of n, the others by this oracle (a key outside would be false there); one
        memo (a key's bound is valid whichever computed it).  One view per stage (a
        :class:`_Views` where there are several).  The dense oracle only (itself otherwise,
        or where no record is given)."""
        recs = [(h, rec) for h, rec in recs if rec is not None and rec.C is not None]
        if self.latent or self.data.lowrank is not None or self._span is not None or not recs:
            return self
        views = {h: self._view(h, rec) for h, rec in recs}
        return next(iter(views.values())) if len(views) == 1 else _Views(self, views)

    def _view(self, h: int, rec) -> "PerspectiveOracle":
        view = PerspectiveOracle(restricted_data(self.data, h, rec), self.m, self.iterations, warm_bytes=64e6,
                                 latent=False)
        view.cache, view._inb, view._root = self.cache, self._inb, self
        view._span = (h, int(rec.base), int(rec.var))
        # one program per shape: its times shared by the views of that shape
        view.seconds, view.first_seconds = self._view_seconds.setdefault(view.data.Sigma.shape, ({}, {}))
        return view

    def _holds(self, key) -> bool:
        """Whether a view's reduced problem holds the key: its stage, base G shared, every
        shared and free slot in G + V."""
        h, G, V = self._span
        return key[0] == h and key[1] & G == G and not (key[1] | key[2]) & ~(G | V)

    def get(self, key) -> float:
        return self.cache[key]

    def _batch(self, part, size: int, goals, parents) -> _Batch:
        """The inputs of :func:`perspective_bounds` for the keys ``part`` padded to ``size``
        problems (padding: stage 0, nothing shared or free, run to convergence)."""
        n, m = len(part), self.m
        b = _Batch(h=np.zeros(size, np.int64), shared=np.zeros((size, m)), free=np.zeros((size, m)),
                   price=np.zeros((size, m)), target=np.full(size, np.inf), floor=np.full(size, -np.inf),
                   start=np.zeros((size,) + self._shape), L_start=np.zeros(size))
        b.h[:n] = [k[0] if self._span is None else 0 for k in part]
        b.shared[:n] = mask_bits([k[1] for k in part], m)
        b.free[:n] = mask_bits([k[2] for k in part], m)
        for r, k in enumerate(part):
            for slot, v in k[3]:
                b.price[r, slot] = v
            b.target[r], b.floor[r] = goals.get(k, (np.inf, -np.inf))
            w = self._warm.get(parents.get(k))
            if w is not None:
                b.start[r], b.L_start[r] = w
        return b

    def ensure(self, keys, deadline=None, goals=None, parents=None) -> None:
        """Compute every key not yet known.  A key is (stage, shared bits, free bits, prices)
        with prices a tuple of (slot, price) pairs for the free slots; ``goals`` maps a key
        to its (target, floor) (:func:`perspective_bounds`; default: to convergence) and
        ``parents`` a key to the key whose last iterate starts it."""
        goals, parents = goals or {}, parents or {}
        todo = list(dict.fromkeys(k for k in keys if k not in self.cache))
        if self._span is not None:                 # a view: keys its reduced problem does not hold go to its oracle
            # and keys outside [G, G + V] of their stage's record (its reduced problem does not
            # hold them: computed there they would be false, and the memo is the oracle's)
            other = [k for k in todo if not self._holds(k)]
            if other:
                self._root.ensure(other, deadline, goals, parents)
                todo = [k for k in todo if self._holds(k)]
        lo = 0
        while lo < len(todo):
            # every lane costs a whole problem (vmapped loops run to the slowest): the largest
            # size that the pending problems fill, the smallest for the rest
            left = len(todo) - lo
            size = max([s for s in self.sizes if s <= left] or [self.sizes[0]])
            est = self.seconds.get(size)
            if est is None and self.first_seconds:             # not compiled: the worst first run seen
                est = max(self.first_seconds.values())
            if deadline is not None and time.perf_counter() + (est or 0.0) > deadline:
                raise DeadlineReached()
            part = todo[lo: lo + size]
            lo += len(part)
            batch = self._batch(part, size, goals, parents)
            t0 = time.perf_counter()
            with CompileWatch() as watch:
                vals, Sys, Ls, inb = self._run(batch)
            dt = time.perf_counter() - t0
            self.first_seconds.setdefault(size, dt)
            # a compilation is paid once: the next batch of this size costs the run (at least
            # half the last run's estimate, as the stage oracle keeps)
            self.seconds[size] = max(dt - watch.seconds, 0.5 * self.seconds.get(size, 0.0))
            self._root.evaluations += len(part)
            for r, k in enumerate(part):
                self.cache[k] = float(vals[r])
                self._warm[k] = (Sys[r], float(Ls[r]))
                while len(self._warm) > self._warm_max:
                    self._warm.popitem(last=False)
                self._inb[k] = inb[r]
                while len(self._inb) > self._inb_max:
                    self._inb.popitem(last=False)

    def _run(self, batch: _Batch):
        """(bounds, warm starts, curvatures, inb) of one batch (host arrays)."""
        if self.latent:
            vals, Gams, inb = latent_bounds_jit(
                self.data, batch.h, batch.shared, batch.free, batch.price, batch.target, batch.start,
                iterations=LATENT_ITERATIONS)
            return np.asarray(vals), np.asarray(Gams), np.zeros(len(batch.h)), np.asarray(inb)
        out = _bounds_jit(self.data, *batch, self.iterations,
                          per_node_nu=np.asarray(self.per_node_nu))
        return tuple(np.asarray(x) for x in out)

    def shared_bound(self, key, slot: int) -> float:
        """A proven lower bound on the key's schedules that share ``slot`` (one of its free
        slots; -inf where it is not known any more or the bound does not apply)."""
        row = self._inb.get(key)
        if row is None:
            return -math.inf
        self._inb.move_to_end(key)                 # least recently used goes first
        return float(row[slot])


class _Views:
    """Several stages' views (:meth:`PerspectiveOracle.restricted`) as one oracle: each key
    goes to its stage's view (the rest to the oracle); one memo, the oracle's."""

    def __init__(self, root: PerspectiveOracle, views):
        self.root, self.views = root, views
        self.cache, self._inb = root.cache, root._inb

    def ensure(self, keys, deadline=None, goals=None, parents=None) -> None:
        by = {}
        for k in keys:
            by.setdefault(self.views.get(k[0], self.root), []).append(k)
        for oracle, part in by.items():
            oracle.ensure(part, deadline, goals, parents)

    def get(self, key) -> float:
        return self.cache[key]

    def shared_bound(self, key, slot: int) -> float:
        return self.root.shared_bound(key, slot)
