"""A plain NumPy, one-schedule-at-a-time implementation of the same Theorem 4 computation.

It is what a user would otherwise write: the CIB filter with a block pseudo-inverse
update, the Riccati recursion with np.linalg.pinv, a Python loop over stages.  Used by
bench/bench_exhaustive.py as the throughput baseline (and checked against the JAX path).
"""

from __future__ import annotations

import numpy as np


def stage_arrays_np(problem, info):
    """Stage matrices in the layout's natural (unpermuted) component order."""
    P = problem.params
    H, dx = problem.horizon, problem.state_dim
    dy, du = sum(problem.obs_dims), sum(problem.control_dims)
    n_Z, n_V = info.n_Z, info.n_V
    D_s = n_Z - dx
    T = np.zeros((H + 1, n_V, n_Z))
    Tu = np.zeros((H + 1, n_V, du))
    SigN = np.zeros((H + 1, n_V, n_V))
    for h in range(H + 1):
        A = P.A[h - 1] if h >= 1 else np.zeros((dx, dx))
        B = P.B[h - 1] if h >= 1 else np.zeros((dx, du))
        Qn = P.Sigma_0[h - 1] if h >= 1 else P.Sigma_1
        E = P.E[h] if h < H else np.zeros((dy, dx))
        So = P.Sigma_obs[h] if h < H else np.zeros((dy, dy))
        T[h, :dx, :dx] = A
        T[h, dx:dx + dy, :dx] = E @ A
        T[h, dx + dy:, dx:] = np.eye(D_s)
        Tu[h, :dx] = B
        Tu[h, dx:dx + dy] = E @ B
        SigN[h, :dx, :dx] = Qn
        SigN[h, :dx, dx:dx + dy] = Qn @ E.T
        SigN[h, dx:dx + dy, :dx] = E @ Qn
        SigN[h, dx:dx + dy, dx:dx + dy] = E @ Qn @ E.T + So
    return T, Tu, SigN


def control_cost_np(problem, info, stages, bits):
    """c~_0 of one schedule (bits in the spec's option order)."""
    lay = info.layout
    H, dx = problem.horizon, problem.state_dim
    T, Tu, SigN = stages
    inv = np.argsort(lay.perm, axis=1)                   # layout arrays are stored permuted
    mask = lay.base_mask.copy()
    for o in np.flatnonzero(np.asarray(bits)):
        mask[lay.opt_stage[o], lay.opt_comp[o][lay.opt_on[o] > 0]] += 1.0
    mask = np.take_along_axis(mask, inv, axis=1)
    sel = np.stack([lay.sel[h][:, inv[h]] for h in range(H + 1)])
    Sig = np.zeros((info.n_Z, info.n_Z))
    filt = []
    for h in range(H + 1):                               # forward: CIB filter
        SV = T[h] @ Sig @ T[h].T + SigN[h]
        m = np.flatnonzero(mask[h] > 0.5)
        if len(m):
            K = SV[:, m] @ np.linalg.pinv(SV[np.ix_(m, m)], rcond=1e-11, hermitian=True)
            post = SV - K @ SV[m]
            Gm = np.zeros_like(SV)
            Gm[:, m] = K
        else:
            post, Gm = SV, np.zeros_like(SV)
        filt.append((Sig, sel[h] @ Gm @ T[h] @ Sig, sel[h] @ (SV - post) @ sel[h].T))
        Sig = sel[h] @ post @ sel[h].T
    R = np.zeros((info.n_Z, info.n_Z))
    R[:dx, :dx] = problem.params.Q1[H]
    c = 0.0
    P = problem.params
    du = sum(problem.control_dims)
    for h in range(H, -1, -1):                           # backward: Riccati recursion
        Sig, C, D = filt[h]
        Q1 = P.Q1[h - 1] if h >= 1 else np.zeros((dx, dx))
        Q2 = P.Q2[h - 1] if h >= 1 else np.zeros((du, du))
        L1, L2 = sel[h] @ Tu[h], sel[h] @ T[h]
        Lam = Q2 + L1.T @ R @ L1
        Eh = -np.linalg.pinv(Lam, hermitian=True) @ L1.T @ R @ L2
        fr, fc = lay.free_row[h], lay.free_col[h]
        on = lay.free_on[h] > 0
        fr, fc = fr[on], fc[on]
        b = L1.T @ R @ C
        Hq = Lam[np.ix_(fr, fr)] * Sig[np.ix_(fc, fc)]
        bq = b[fr, fc]
        f = -np.linalg.pinv(Hq, rcond=1e-11, hermitian=True) @ bq if len(fr) else np.zeros(0)
        c = np.trace(Q1 @ Sig[:dx, :dx]) + f @ Hq @ f + 2 * bq @ f + np.vdot(D, R) + c
        Acl = L2 + L1 @ Eh
        Rn = Acl.T @ R @ Acl + Eh.T @ Q2 @ Eh
        Rn[:dx, :dx] += Q1
        R = 0.5 * (Rn + Rn.T)
    return c
