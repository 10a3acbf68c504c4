"""The perspective bound's operators in structured form, for teams of hundreds of agents
(docs/bounded.md, "The structured perspective oracle").

A perspective iteration multiplies Lambda_h (du x du) and Sigma_h (n x n) by (du, n)
matrices: O(du n (du + n)) in dense form.  In most large teams both are a block-diagonal
matrix plus one of rank at most d_x:

    Sigma_h  = F F' + N,    N = Cov(Z_h | X_h), diagonal where observation noises are
                            independent (F: (n, r), r <= d_x, from the state's block),
    Lambda_h = Q2_h + U U', Q2_h block-diagonal by agent, U = B_h' P_{h+1}^{1/2} (du, r),

and conditioning on shared components keeps the form (the state's latent factor gets an
r x r posterior).  Then an iteration costs O(du n (b + r)), b the largest control block.

*What is bounded.*  The oracle uses Sigma~ = F F' + D~ and Lambda~ = Q2~ + U U', with D~
the diagonal of N less each row's off-diagonal mass (observation rows) and Q2~ = Q2 less
each row's mass of the residual Lambda - Q2 - U U'; both differences are diagonally
dominant, so Sigma~ <= Sigma and Lambda~ <= Lambda.  Every stage cost is
min over W of tr(M' Lambda M Sigma) (M = K + W, W in the sharing pattern), linear and
monotone in Lambda and Sigma, and conditioning (a Schur complement) is monotone too, so
each f_h computed with (Sigma~, Lambda~) is at most the true one and the perspective bound
of the structured problem is a bound of the true problem.  Where N is diagonal (the
common case) the two problems agree to rounding.

Shapes: H stages, n = n_Z, du controls, r = d_x factor columns (zero-padded), b control
block size, G agents, bq own entries of one agent, nq own entries.
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import psd_solve
from ..types import Arr, Float, Int

__all__ = ["LowRankData", "lowrank_data", "LowRankOps", "lowrank_ops", "conditioned_factor", "shared_components", "q2_apply", "lam_apply",
           "lam_inv_apply", "q2_block", "iteration_work", "latent_work",
           "exact", "EXACT_MARGIN", "BOUND_MARGIN", "COND_MAX"]

_TINY = float(np.finfo(np.float64).tiny)
#: An observation component is "noisy enough" for the structured form where its variance
#: given the state is at least this share of its variance (else: the dense oracle).
NOISE_MIN = 1e-9
#: Lambda_h - Q2_h must have rank <= d_x within this share of Lambda_h's largest entry.
RESIDUAL_MAX = 1e-10
#: Lambda~'s condition number at most this (estimated from above: Q2~'s largest row sum plus
#: ||U||^2, over Q2~'s least block eigenvalue): the Woodbury inverse loses about eps times
#: it, and that error enters the certificate's M^{-1} term (at 4e9 a bound passed the
#: enumerated minimum by 5e-8; at 1e7 by 1e-10).
COND_MAX = 1e6


class LowRankData(NamedTuple):
    """Node-independent structured data of every stage (a pytree of arrays).

    F:      (H, n, r)   Sigma_h = F F' + N_h (zero columns where the state's block has rank < r)
    d:      (H, n)      D~: N_h's diagonal less each observation row's off-diagonal mass (0 on the state)
    q_idx:  (H, du, b)  Q2~'s nonzero columns in each row (its agent's controls; padding: the row)
    q_val:  (H, du, b)  their values (0 on padding)
    qi_val: (H, du, b)  the same entries of Q2~^{-1}
    U:      (H, du, r)  Lambda~ = Q2~ + U U'
    V:      (H, du, r)  Q2~^{-1} U
    CL:     (H, r, r)   (I + U' Q2~^{-1} U)^{-1}  (Woodbury: Lambda~^{-1} = Q2~^{-1} - V CL V')
    grp:    (H, G, bq)  the own entries grouped by agent: positions in fr/fc (nq: padding)
    grp_on: (H, G, bq)  1 on real positions
    col_rows: (H, n, bo) each Z column's own rows (its owner's controls with an own entry
                        there; padding 0), col_on (H, n, bo) 1 on real ones (:mod:`.latent`)
    var:    (H, n)      Sigma_h's diagonal (the variances below which a component counts as known)
    margin: (H,)        the largest share of a diagonal entry that D~ or Q2~ gave up (0 where
                        N_h is diagonal and Lambda_h - Q2_h has rank <= d_x exactly; at
                        rounding level the structured problem is the problem itself)
    """

    F: Float[Arr, "H n r"]
    d: Float[Arr, "H n"]
    q_idx: Int[Arr, "H du b"]
    q_val: Float[Arr, "H du b"]
    qi_val: Float[Arr, "H du b"]
    U: Float[Arr, "H du r"]
    V: Float[Arr, "H du r"]
    CL: Float[Arr, "H r r"]
    grp: Int[Arr, "H G bq"]
    grp_on: Float[Arr, "H G bq"]
    col_rows: Int[Arr, "H n bo"]
    col_on: Float[Arr, "H n bo"]
    var: Float[Arr, "H n"]
    margin: Float[Arr, "H"]


#: The structured stage values stand for the true ones (:func:`exact`) where the margins,
#: weighted by the stages' costs, are at most this share of the smallest total: a stage cost
#: of the structured problem is below the true one by at most about 4 x its margin x its
#: value (Sigma - Sigma~ <= 2 margin D by Gershgorin, the same for Lambda), and f_h(sigma) <=
#: f_h(no sharing); so every total is low by at most a tenth of the certificate's GAP_RTOL.
#: The margins of independent noises are rounding: about 3e-13 at n = 60, 8e-13 at n = 300,
#: 3e-9 at a stage whose state variance is 1e4 times its noises' (there weighted: 7e-12).
EXACT_MARGIN = 2.5e-11
#: The structured bound replaces the dense one only where every margin is at most this
#: (with correlated noises it is weaker: 0.35-1.2 % of the optimum below the dense bound at
#: margins 0.13-0.16), unless the dense bound is too costly to run at all.
BOUND_MARGIN = 1e-3


def exact(lr: Optional["LowRankData"], values=None, scale: Optional[float] = None) -> bool:
    """Whether ``lr``'s stage costs may stand for the true ones (upper bounds, incumbents),
    not only bound them from below: sum_h margin_h values_h <= EXACT_MARGIN |scale|, with
    ``values`` (H,) each stage's cost with nothing shared (an upper bound on its costs) and
    ``scale`` the smallest total (the full-sharing control cost); without them, every margin
    <= EXACT_MARGIN (the same rule where every stage costs at most the total)."""
    if lr is None:
        return False
    margin = np.asarray(lr.margin, np.float64)
    if values is None:
        return float(np.max(margin, initial=0.0)) <= EXACT_MARGIN
    weighted = float(np.sum(margin * np.maximum(np.asarray(values, np.float64), 0.0)))
    return weighted <= EXACT_MARGIN * abs(float(scale))


def iteration_work(du: int, n: int, r: int, b: int) -> float:
    """One structured iteration's cost in the unit of the dense oracle's multiply-adds: about
    40 + 4 b + 8 r passes over a (du, n) matrix (each pass is memory-bound, and costs about
    what a multiply-add of the dense products does; measured on a 2-core CPU against the dense
    iteration at n = 40-1000, docs/bounded.md)."""
    return float(du) * n * (40 + 4 * b + 8 * r)


def latent_work(du: int, n: int, r: int, b: int) -> float:
    """One evaluation of the latent dual (:mod:`.latent`) in the same unit: about 10 passes
    over its (du, r) and (n, b) arrays (products with Lambda~^{-1}, the columns' own blocks)."""
    return 10.0 * (float(du) * r * (r + b) + float(n) * b * (b + r))


def _sigma_factor(S: np.ndarray, dx: int):
    """{F (n, dx), d: D~ (n,), margin} of one stage's Sigma (n, n) with the state first, or
    None where some observation component is (nearly) noise-free or N is far from diagonal."""
    n = S.shape[0]
    F = np.zeros((n, dx))
    w, V = np.linalg.eigh(0.5 * (S[:dx, :dx] + S[:dx, :dx].T))
    top = max(float(w[-1]) if w.size else 0.0, 0.0)
    keep = w > 1e-13 * top if top > 0 else np.zeros(dx, bool)
    F[:, :int(keep.sum())] = S[:, :dx] @ (V[:, keep] / np.sqrt(w[keep]))
    N = S - F @ F.T
    obs = np.arange(n) >= dx
    dN = np.diagonal(N).copy()
    off = np.abs(N[np.ix_(obs, obs)]).sum(axis=1) - np.abs(dN[obs])
    d = np.zeros(n)
    d[obs] = dN[obs] - off
    var = np.diagonal(S)
    alive = obs & (var > 1e-300)
    if np.any(alive & ((dN <= NOISE_MIN * var) | (d < 0.5 * dN))):
        return None
    d[~alive] = 0.0
    margin = float(np.max(off[alive[obs]] / dN[alive], initial=0.0))
    return dict(F=F, d=d, margin=margin)


def _blocks(control_dims: Sequence[int]):
    """Per control row: its agent, and its agent's rows padded to the largest block
    (padding: the row itself)."""
    offs = np.concatenate([[0], np.cumsum(control_dims)]).astype(np.int64)
    du, b = int(offs[-1]), max(1, max(control_dims, default=1))
    agent = np.searchsorted(offs, np.arange(du), side="right") - 1
    idx = np.tile(np.arange(du)[:, None], (1, b))
    on = np.zeros((du, b), bool)
    for a in range(len(control_dims)):
        rows = np.arange(offs[a], offs[a + 1])
        idx[rows, :rows.size] = rows[None, :]
        on[rows, :rows.size] = True
    return agent, idx, on


def _lambda_factor(Lam: np.ndarray, Q2: np.ndarray, B: np.ndarray, idx, on):
    """{q_val, qi_val, U, V, CL, margin} of one stage, or None where Q2 is not
    block-diagonal by agent or Lambda - Q2 is not of rank <= d_x (B' P B)."""
    du, dx = Lam.shape[0], B.shape[0]
    inblock = np.zeros((du, du), bool)
    inblock[np.repeat(np.arange(du), idx.shape[1])[on.ravel()], idx[on]] = True
    if np.any(Q2[~inblock] != 0.0):
        return None
    L0 = Lam - Q2
    G = B @ B.T
    g, Vg = np.linalg.eigh(0.5 * (G + G.T))
    gk = g > 1e-13 * max(float(g[-1]), _TINY)
    Gp = (Vg[:, gk] / g[gk]) @ Vg[:, gk].T
    X = Gp @ (B @ L0 @ B.T) @ Gp
    w, Vx = np.linalg.eigh(0.5 * (X + X.T))
    wk = w > 0
    U = np.zeros((du, dx))
    U[:, :int(wk.sum())] = B.T @ (Vx[:, wk] * np.sqrt(w[wk]))
    E = L0 - U @ U.T
    scale = float(np.max(np.abs(Lam), initial=0.0))
    if not np.max(np.abs(E), initial=0.0) <= RESIDUAL_MAX * scale:
        return None
    e = np.abs(E).sum(axis=1)                              # each row's residual mass
    Qt = Q2 - np.diag(e)
    rows = np.arange(du)[:, None]
    q_val = np.where(on, Qt[rows, idx], 0.0)
    Qi = np.zeros_like(Qt)
    low = np.inf                                           # Q2~'s least block eigenvalue
    for blk in {tuple(idx[i][on[i]]) for i in range(du)}:
        sub = Qt[np.ix_(blk, blk)]
        w_b, V_b = np.linalg.eigh(0.5 * (sub + sub.T))
        if not w_b[0] > 0:
            return None
        low = min(low, float(w_b[0]))
        Qi[np.ix_(blk, blk)] = (V_b / w_b) @ V_b.T
    qi_val = np.where(on, Qi[rows, idx], 0.0)
    high = float(np.max(np.abs(Qt).sum(axis=1))) + float(np.linalg.norm(U, 2)) ** 2
    if not high <= COND_MAX * low:
        return None
    V = Qi @ U
    CL = np.linalg.inv(np.eye(dx) + U.T @ V)
    margin = float(np.max(e / np.diagonal(Q2), initial=0.0))
    return dict(q_val=q_val, qi_val=qi_val, U=U, V=V, CL=CL, margin=margin)


def _own_groups(fr: np.ndarray, fc: np.ndarray, fon: np.ndarray, agent: np.ndarray):
    """{grp (G, bq), grp_on (G, bq)}: one stage's own entries by their rows' agent, or
    None where one Z column has own entries of two agents."""
    nq, G = fr.shape[0], int(agent.max(initial=-1)) + 1
    real = np.flatnonzero(fon > 0)
    who = agent[fr[real]]
    cols = fc[real]
    order = np.lexsort((who, cols))                    # by column, then agent
    c, w = cols[order], who[order]
    if np.any((c[1:] == c[:-1]) & (w[1:] != w[:-1])):
        return None
    counts = np.bincount(who, minlength=G)
    bq = max(1, int(counts.max(initial=0)))
    by_agent = real[np.argsort(who, kind="stable")]
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(by_agent.size) - np.repeat(start, counts)
    grp = np.full((G, bq), nq, np.int64)
    on = np.zeros((G, bq))
    grp[np.repeat(np.arange(G), counts), slot] = by_agent
    on[np.repeat(np.arange(G), counts), slot] = 1.0
    return dict(grp=grp, grp_on=on)


def _column_rows(fr: np.ndarray, fc: np.ndarray, fon: np.ndarray, n: int):
    """(rows (n, bo), on (n, bo)): each Z column's own rows (padding 0, on 0)."""
    real = np.flatnonzero(fon > 0)
    cols, rws = fc[real], fr[real]
    counts = np.bincount(cols, minlength=n)
    bo = max(1, int(counts.max(initial=0)))
    order = np.argsort(cols, kind="stable")
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(real.size) - np.repeat(start, counts)
    rows, on = np.zeros((n, bo), np.int64), np.zeros((n, bo))
    rows[cols[order], slot] = rws[order]
    on[cols[order], slot] = 1.0
    return rows, on


def lowrank_data(Sigma, Lam, fr, fc, fon, Q2, B, control_dims: Sequence[int]) -> Optional[LowRankData]:
    """The structured form of every stage (host side, O(H n^2 d_x)), or None where some
    stage lacks it (then the dense oracle is used).  Sigma (H, n, n), Lam (H, du, du) of the
    stage data; fr, fc, fon (H, nq); Q2 (H, du, du) and B (H, dx, du) of the problem."""
    Sigma, Lam, Q2, B = (np.asarray(x, np.float64) for x in (Sigma, Lam, Q2, B))
    fr, fc, fon = (np.asarray(x) for x in (fr, fc, fon))
    H, dx = Sigma.shape[0], B.shape[1]
    agent, idx, on = _blocks(control_dims)
    parts = []
    for h in range(H):
        sig = _sigma_factor(Sigma[h], dx)
        lam = _lambda_factor(Lam[h], Q2[h], B[h], idx, on)
        grp = _own_groups(fr[h], fc[h], fon[h], agent)
        if sig is None or lam is None or grp is None:
            return None
        parts.append({**sig, **lam, **grp, "var": np.diagonal(Sigma[h]).copy(),
                      "margin": max(sig["margin"], lam["margin"])})
    col = [_column_rows(fr[h], fc[h], fon[h], Sigma.shape[1]) for h in range(H)]
    bo = max(c[0].shape[1] for c in col)
    for pt, (rows, on) in zip(parts, col):
        pt["col_rows"] = np.pad(rows, ((0, 0), (0, bo - rows.shape[1])))
        pt["col_on"] = np.pad(on, ((0, 0), (0, bo - on.shape[1])))
    bq = max(pt["grp"].shape[1] for pt in parts)            # stages' own-entry counts differ
    nq = fr.shape[1]
    for pt in parts:
        pad = bq - pt["grp"].shape[1]
        pt["grp"] = np.pad(pt["grp"], ((0, 0), (0, pad)), constant_values=nq)
        pt["grp_on"] = np.pad(pt["grp_on"], ((0, 0), (0, pad)))
    fields = {k: np.stack([pt[k] for pt in parts]) for k in LowRankData._fields if k != "q_idx"}
    fields["q_idx"] = np.broadcast_to(idx, (H,) + idx.shape)
    return LowRankData(**{k: jnp.asarray(x) for k, x in fields.items()})


def shared_components(col_slot, mask):
    """J (n,): 1 on the components of the slots in ``mask`` (m,) 0/1, from each component's
    slot ``col_slot`` (n,; m: no slot) (a gather, not a scatter)."""
    return jnp.concatenate([mask, jnp.zeros(1, mask.dtype)])[col_slot]


def q2_apply(q_idx, val, Y):
    """Q2~ Y (val = q_val) or Q2~^{-1} Y (val = qi_val) for Y (du, k): each row's agent block."""
    if val.shape[1] == 1:                           # Q2 diagonal: the neighbour is the row itself
        return val * Y
    return jnp.einsum("ik,ikn->in", val, Y[q_idx])


def lam_apply(q_idx, q_val, U, Y):
    """Lambda~ Y = Q2~ Y + U (U' Y) for Y (du, k)."""
    return q2_apply(q_idx, q_val, Y) + U @ (U.T @ Y)


def lam_inv_apply(q_idx, qi_val, V, CL, Y):
    """Lambda~^{-1} Y (Woodbury: Q2~^{-1} Y - V CL V' Y) for Y (du, k)."""
    return q2_apply(q_idx, qi_val, Y) - V @ (CL @ (V.T @ Y))


def q2_block(q_idx, q_val, rows):
    """Q2~[rows, rows] for index sets rows (..., k) (zero between different agents' rows)."""
    return jnp.sum(q_val[rows][..., :, None, :] * (q_idx[rows][..., :, None, :] == rows[..., None, :, None]), axis=-1)


class LowRankOps(NamedTuple):
    """One node's structured operators (a pytree): Sigma~ conditioned on the node's shared
    components is Gn Gn' + diag(dn); the own entries' Hessian is blockdiag(Bq) + W W'.

    Lambda~ part: q_idx, q_val, qi_val (du, b), U, V (du, r), CL (r, r) as in
    :class:`LowRankData`.  Gn (n, r), dn (n,).  fr, fc (nq,), fon (nq,) the own entries
    (fon: 1 where real and its column still uncertain).  grp (G, bq), grp_on (G, bq),
    Binv (G, bq, bq) the blocks' inverses, BW (nq, r r) = blockdiag(Bq)^{-1} W, W (nq, r r),
    Cw (r r, r r) = (I + W' BW)^{-1}."""

    q_idx: Int[Arr, "du b"]
    q_val: Float[Arr, "du b"]
    qi_val: Float[Arr, "du b"]
    U: Float[Arr, "du r"]
    V: Float[Arr, "du r"]
    CL: Float[Arr, "r r"]
    Gn: Float[Arr, "n r"]
    dn: Float[Arr, "n"]
    fr: Int[Arr, "nq"]
    fc: Int[Arr, "nq"]
    fon: Float[Arr, "nq"]
    grp: Int[Arr, "G bq"]
    grp_on: Float[Arr, "G bq"]
    Binv: Float[Arr, "G bq bq"]
    W: Float[Arr, "nq rr"]
    BW: Float[Arr, "nq rr"]
    Cw: Float[Arr, "rr rr"]

    def _q2(self, val, Y):
        return q2_apply(self.q_idx, val, Y)

    def lam(self, Y):
        """Lambda~ Y for Y (du, n)."""
        return lam_apply(self.q_idx, self.q_val, self.U, Y)

    def lam_inv(self, Y):
        """Lambda~^{-1} Y (Woodbury)."""
        return lam_inv_apply(self.q_idx, self.qi_val, self.V, self.CL, Y)

    def sig(self, Y):
        """Y Sigma~ (Sigma~ conditioned on the node's shared components) for Y (du, n)."""
        return (Y @ self.Gn) @ self.Gn.T + Y * self.dn[None, :]

    def own_rhs(self, A):
        """(A Sigma~)[fr, fc] (nq,) for A (du, n)."""
        return jnp.sum((A @ self.Gn)[self.fr] * self.Gn[self.fc], axis=1) + A[self.fr, self.fc] * self.dn[self.fc]

    def _blocks_apply(self, x):
        xp = jnp.concatenate([x, jnp.zeros((1,) + x.shape[1:], x.dtype)])
        xb = xp[self.grp] * self.grp_on.reshape(self.grp_on.shape + (1,) * (x.ndim - 1))
        yb = jnp.einsum("gab,gb...->ga...", self.Binv, xb)
        return jnp.zeros_like(xp).at[self.grp].add(yb)[:-1]

    def own_solve(self, b):
        """Hq^{-1} b (nq,) on the live own entries (0 on the others)."""
        z = self._blocks_apply(b * self.fon)
        return (z - self.BW @ (self.Cw @ (self.W.T @ z))) * self.fon

    def q_grad(self, Kpad, y, gated):
        """(q, its gradient on the gated entries) at y (du, n), the own entries optimal, as
        :func:`..perspective._q_grad` computes them, with one rank-2r product for
        Lambda M Sigma (LMS = [Lambda M Gn, U] [Gn'; (U' M) diag(dn)] + (Q2~ M) diag(dn))
        instead of one per factor: the iteration is bound by passes over (du, n) arrays."""
        Gn, dn, U = self.Gn, self.dn, self.U
        fr, fc = self.fr, self.fc
        KY = Kpad + y
        qKY = self._q2(self.q_val, KY)
        S1 = U.T @ KY                                                        # (r, n)
        AGn = qKY @ Gn + U @ (S1 @ Gn)                                       # Lambda KY Gn (du, r)
        A_own = qKY[fr, fc] + jnp.sum(U[fr] * S1[:, fc].T, axis=1)          # (Lambda KY)[fr, fc]
        b = (jnp.sum(AGn[fr] * Gn[fc], axis=1) + A_own * dn[fc]) * self.fon  # own entries' gradient / 2
        u = -self.own_solve(b)
        M = KY.at[fr, fc].add(u)
        qM = self._q2(self.q_val, M)
        S2 = S1.at[:, fc].add(U[fr].T * u[None, :])                          # U' M
        X = qM @ Gn + U @ (S2 @ Gn)                                          # Lambda M Gn
        LMS = jnp.concatenate([X, U], axis=1) @ jnp.concatenate([Gn.T, S2 * dn[None, :]], axis=0) + qM * dn[None, :]
        return jnp.vdot(LMS, M), gated * (2.0 * LMS)

    def own_value(self, K):
        """f~ at the node with nothing gated: q(K + E) with the own entries E optimal, K (du,
        dx) the centralized gain on the state's columns.  Every term is a product with the thin
        factors or the agents' own blocks, O((du + nq) r^2 + G bq^2 b): no (du, n) array (the
        same value as :meth:`q_grad` at y = 0, which costs O(du n (b + r)))."""
        Gn, dn, fr, fc = self.Gn, self.dn, self.fr, self.fc
        dx = K.shape[1]
        KG = K @ Gn[:dx]                                                     # (du, r)
        LK = self.lam(K)
        on_state = jnp.where(fc < dx, LK[fr, jnp.minimum(fc, dx - 1)], 0.0)  # (Lambda K)[fr, fc]
        b = (jnp.sum(self.lam(KG)[fr] * Gn[fc], axis=1) + on_state * dn[fc]) * self.fon
        u = -self.own_solve(b)
        V = KG.at[fr].add(u[:, None] * Gn[fc])                              # M Gn
        # sum_c dn_c m_c' Lambda~ m_c: pairs of own entries in one column, within one agent
        up = jnp.concatenate([u, jnp.zeros(1, u.dtype)])[self.grp] * self.grp_on
        pad = lambda x, v: jnp.concatenate([x, jnp.full((1,), v, x.dtype)])  # noqa: E731
        ra, ca = pad(fr, 0)[self.grp], pad(fc, 0)[self.grp]
        Lab = q2_block(self.q_idx, self.q_val, ra) + jnp.einsum("gar,gbr->gab", self.U[ra], self.U[ra])
        Dab = (ca[:, :, None] == ca[:, None, :]) * dn[ca][:, :, None]
        noise = jnp.einsum("ga,gab,gb->", up, Lab * Dab, up)
        return jnp.vdot(V, self.lam(V)) + noise

    def lam_own(self, u, n: int):
        """Lambda~ E (du, n), E the own entries' values u (nq,) placed at (fr, fc)."""
        E = jnp.zeros((self.U.shape[0], n), u.dtype).at[self.fr, self.fc].add(u * self.fon)
        return self.lam(E)


def conditioned_factor(F, d, J):
    """(Gn (n, r), dn (n,)): Sigma~ = F F' + diag(d) conditioned on the components J (n,)
    0/1: the state's latent factor's posterior (I + F_J' D_J^{-1} F_J)^{-1} = L^{-T} L^{-1},
    Gn = F~ L^{-T}, F~ and d with J's rows zeroed."""
    w = jnp.where((J > 0) & (d > 0), 1.0 / jnp.where(d > 0, d, 1.0), 0.0)
    r = F.shape[1]
    info = jnp.eye(r, dtype=F.dtype) + F.T @ (w[:, None] * F)
    L = jnp.linalg.cholesky(0.5 * (info + info.T))
    keep = 1.0 - J
    Gn = jax.scipy.linalg.solve_triangular(L, (keep[:, None] * F).T, lower=True).T
    return Gn, keep * d


def lowrank_ops(lr: LowRankData, h, J, live_diag_min, fr, fc, fon) -> LowRankOps:
    """The node's :class:`LowRankOps` at stage h (a scalar): J (n,) 0/1 the shared
    components, ``live_diag_min`` (n,) the variance below which a component counts as known,
    fr, fc, fon (nq,) the stage's own entries."""
    Gn, dn = conditioned_factor(lr.F[h], lr.d[h], J)
    U = lr.U[h]
    var = jnp.sum(Gn * Gn, axis=1) + dn
    live = (fon > 0) & (var[fc] > live_diag_min[fc])
    on_q = live.astype(Gn.dtype)
    pad = lambda x, v: jnp.concatenate([x, jnp.full((1,), v, x.dtype)])  # noqa: E731
    grp, frp, fcp, onp = lr.grp[h], pad(fr, 0), pad(fc, 0), pad(on_q, 0.0)
    on = lr.grp_on[h] * onp[grp]                                              # (G, bq)
    ra, ca = frp[grp], fcp[grp]
    q_idx, q_val = lr.q_idx[h], lr.q_val[h]
    Qab = q2_block(q_idx, q_val, ra)
    same = (ca[:, :, None] == ca[:, None, :]).astype(Gn.dtype)
    Dab = same * dn[ca][:, :, None]
    Gab = jnp.einsum("gar,gbr->gab", Gn[ca], Gn[ca])
    Uab = jnp.einsum("gar,gbr->gab", U[ra], U[ra])
    m2 = on[:, :, None] * on[:, None, :]
    eye = jnp.eye(grp.shape[1], dtype=Gn.dtype)
    Bq = (Qab * (Gab + Dab) + Uab * Dab) * m2 + eye * (1.0 - on)[:, None, :]
    Binv = jax.vmap(lambda M: psd_solve(M, eye, unroll=True))(Bq) * m2
    W = (U[fr][:, :, None] * Gn[fc][:, None, :]).reshape(fr.shape[0], -1) * on_q[:, None]
    ops = LowRankOps(q_idx=q_idx, q_val=q_val, qi_val=lr.qi_val[h], U=U, V=lr.V[h], CL=lr.CL[h], Gn=Gn, dn=dn,
                     fr=fr, fc=fc, fon=on_q, grp=grp, grp_on=on, Binv=Binv, W=W, BW=W, Cw=jnp.eye(W.shape[1]))
    BW = jax.vmap(ops._blocks_apply, in_axes=1, out_axes=1)(W)
    core = jnp.eye(W.shape[1], dtype=W.dtype) + W.T @ BW
    Cw = psd_solve(0.5 * (core + core.T), jnp.eye(W.shape[1], dtype=W.dtype), unroll=True)
    return ops._replace(BW=BW, Cw=Cw)
