"""Independent exact reference: the Ho-Chu static reduction, solved as a convex QP in NumPy.

Under partial nestedness the optimal linear team strategy of a fixed schedule can be found
by writing each U_{i,h} as a linear function G of the *zero-control* observations
Y^0_{j,t} in agent i's information at h, and minimising the (convex, quadratic) expected
cost over the gains.  Nothing here uses the library's filter, Riccati recursion, layout or
information-structure code: only the problem's arrays, its release table and the shares.
"""

from __future__ import annotations

import numpy as np


def information_sets(release, shares, n, H):
    """labels[(i, h)] = set of observation labels (j, t) agent i knows at h^+ (1-based).

    release: n x H table of release times or None; shares: {(i, t): share time}.
    """
    common = {}
    for i in range(1, n + 1):
        for t in range(1, H + 1):
            c = release[i - 1][t - 1]
            s = shares.get((i, t))
            if s is not None:
                c = s if c is None else min(c, s)
            common[(i, t)] = c
    labels = {}
    for i in range(1, n + 1):
        for h in range(1, H + 1):
            L = {(i, t) for t in range(1, h + 1)}
            L |= {(j, t) for (j, t), c in common.items() if t <= h and c is not None and c <= h}
            labels[(i, h)] = L
    return labels


def primitives(problem):
    """Linear maps from the primitive randomness xi = [X_1, W_0 (H dx), W_obs (H dy)].

    Returns (S, Xmap, Bmap, Ymap, YB): Cov(xi); zero-control states X^0_h = Xmap[h-1] xi
    (h = 1..H+1); the effect of the controls on the state, X_h = X^0_h + Bmap[h-1] U;
    zero-control observations Y^0 = Ymap xi; and Y = Y^0 + YB U.
    """
    P = problem.params
    A, B, E = (np.asarray(x) for x in (P.A, P.B, P.E))
    H, dx = A.shape[0], A.shape[1]
    dy, du = E.shape[1], B.shape[2]
    nxi = dx + H * dx + H * dy
    S = np.zeros((nxi, nxi))
    S[:dx, :dx] = P.Sigma_1
    for h in range(H):
        o = dx + h * dx
        S[o:o + dx, o:o + dx] = P.Sigma_0[h]
        o = dx + H * dx + h * dy
        S[o:o + dy, o:o + dy] = P.Sigma_obs[h]
    Xmap = np.zeros((H + 1, dx, nxi))
    Xmap[0][:, :dx] = np.eye(dx)
    Bmap = np.zeros((H + 1, dx, H * du))
    for h in range(H):
        Xmap[h + 1] = A[h] @ Xmap[h]
        Xmap[h + 1][:, dx + h * dx: dx + (h + 1) * dx] += np.eye(dx)
        Bmap[h + 1] = A[h] @ Bmap[h]
        Bmap[h + 1][:, h * du:(h + 1) * du] += B[h]
    Ymap = np.zeros((H * dy, nxi))
    YB = np.zeros((H * dy, H * du))
    for h in range(H):
        Ymap[h * dy:(h + 1) * dy] = E[h] @ Xmap[h]
        Ymap[h * dy:(h + 1) * dy, dx + H * dx + h * dy: dx + H * dx + (h + 1) * dy] += np.eye(dy)
        YB[h * dy:(h + 1) * dy] = E[h] @ Bmap[h]
    return S, Xmap, Bmap, Ymap, YB



def ho_chu(problem, shares, channels=()):
    """Optimal control cost and observation-form gains of the schedule ``shares``.

    Returns (cost, G_obs) with G_obs of shape (H du, H dy): U = G_obs @ Y (actual Y).

    ``channels``: extra common measurements (agent, label_time, share_time, w): every
    component c of Y_{i,t} reaches everyone from share_time on as sqrt(w) Y_c +
    sqrt(1 - w) V_c, V_c ~ N(0, Var(Y^0_c)) independent (the relaxation's channel; under
    partial nestedness its zero-control version is an information variable like Y^0).
    G_obs is then only meaningful without channels.
    """
    P = problem.params
    A, B, E = (np.asarray(x) for x in (P.A, P.B, P.E))
    H, dx = A.shape[0], A.shape[1]
    dy, du = E.shape[1], B.shape[2]
    n = problem.agents
    dys, dus = problem.obs_dims, problem.control_dims
    cy = np.concatenate([[0], np.cumsum(dys)]).astype(int)
    cu = np.concatenate([[0], np.cumsum(dus)]).astype(int)

    S, Xmap, Bmap, Ymap, YB = primitives(problem)
    nxi = S.shape[0]

    Xall = Xmap.reshape((H + 1) * dx, nxi)
    Ball = Bmap.reshape((H + 1) * dx, H * du)
    Q1 = np.zeros(((H + 1) * dx, (H + 1) * dx))
    Q2 = np.zeros((H * du, H * du))
    for h in range(H + 1):
        Q1[h * dx:(h + 1) * dx, h * dx:(h + 1) * dx] = P.Q1[h]
    for h in range(H):
        Q2[h * du:(h + 1) * du, h * du:(h + 1) * du] = P.Q2[h]

    labels = information_sets(problem.release, shares, n, H)
    n_y = Ymap.shape[0]
    if channels:                       # append channel noises to xi and channel outputs to Y^0
        var_y = np.diag(Ymap @ S @ Ymap.T)
        rows, noise = [], []
        for (i, t, s, w) in channels:
            for c in range(dys[i - 1]):
                r = (t - 1) * dy + cy[i - 1] + c
                v = var_y[r] if var_y[r] > 0 else 1.0
                rows.append((r, w))
                noise.append(v)
        m = len(rows)
        S = np.block([[S, np.zeros((nxi, m))], [np.zeros((m, nxi)), np.diag(noise)]])
        Ymap = np.hstack([Ymap, np.zeros((n_y, m))])
        Zrows = np.zeros((m, nxi + m))
        for j, (r, w) in enumerate(rows):
            Zrows[j] = np.sqrt(w) * Ymap[r]
            Zrows[j, nxi + j] = np.sqrt(1.0 - w)
        Ymap = np.vstack([Ymap, Zrows])
        Xall = np.hstack([Xall, np.zeros((Xall.shape[0], m))])
        chan_cols = []
        j = 0
        for (i, t, s, w) in channels:
            chan_cols.append((s, [n_y + j + c for c in range(dys[i - 1])]))
            j += dys[i - 1]
    else:
        chan_cols = []

    Sy = Ymap @ S @ Ymap.T
    Sxy = Xall @ S @ Ymap.T
    M = Ball.T @ Q1 @ Ball + Q2
    lin = Ball.T @ Q1 @ Sxy            # gradient/2 at G = 0
    const = np.trace(Q1 @ Xall @ S @ Xall.T)

    free = []
    for h in range(1, H + 1):
        for i in range(1, n + 1):
            cols = [(t - 1) * dy + cy[j - 1] + c for (j, t) in sorted(labels[(i, h)]) for c in range(dys[j - 1])]
            cols += [c for (s, cc) in chan_cols if s <= h for c in cc]
            rows = [(h - 1) * du + r for r in range(cu[i - 1], cu[i])]
            free.extend((r, c) for r in rows for c in cols)
    r_idx = np.array([f[0] for f in free])
    c_idx = np.array([f[1] for f in free])
    Hess = M[np.ix_(r_idx, r_idx)] * Sy[np.ix_(c_idx, c_idx)]
    b = lin[r_idx, c_idx]
    g, *_ = np.linalg.lstsq(Hess, -b, rcond=1e-13)
    cost = const + 2 * b @ g + g @ Hess @ g
    if channels:
        return float(cost), None
    G0 = np.zeros((H * du, H * dy))
    G0[r_idx, c_idx] = g
    # U = G0 Y^0 = G0 (Y - YB U)  =>  U = (I + G0 YB)^{-1} G0 Y
    G_obs = np.linalg.solve(np.eye(H * du) + G0 @ YB, G0)
    return float(cost), G_obs


def shares_of(info, bits):
    """{(agent, label_time): share_time} of a bit vector, from the spec's option order."""
    return {(o.agent, o.label_time): o.share_time for b, o in zip(bits, info.options) if b}


def policy_cost(problem, G_obs):
    """Exact expected control cost of the observation-form strategy U = G_obs Y (closed loop).

    Independent of the library: U = G (Y^0 + YB U)  =>  U = (I - G YB)^{-1} G Y^0.
    """
    P = problem.params
    H, dx = P.A.shape[0], P.A.shape[1]
    du = P.B.shape[2]
    S, Xmap, Bmap, Ymap, YB = primitives(problem)
    nxi = S.shape[0]
    G0 = np.linalg.solve(np.eye(H * du) - G_obs @ YB, G_obs)       # U = G0 Y^0 = G0 Ymap xi
    Umap = G0 @ Ymap
    Xall = Xmap.reshape((H + 1) * dx, nxi) + Bmap.reshape((H + 1) * dx, H * du) @ Umap
    cost = 0.0
    for h in range(H + 1):
        Xh = Xall[h * dx:(h + 1) * dx]
        cost += np.trace(P.Q1[h] @ Xh @ S @ Xh.T)
    for h in range(H):
        Uh = Umap[h * du:(h + 1) * du]
        cost += np.trace(P.Q2[h] @ Uh @ S @ Uh.T)
    return float(cost)


def dense_belief_covariance(problem, slots_h, common_labels, h):
    """Cov([X_h; Y_{slots}] | common observations) by dense joint-Gaussian conditioning.

    Zero control (the covariance is strategy independent); pseudo-inverse for singular cases.
    slots_h: labels (i, t) in the order of the belief vector; common_labels: labels known
    to everyone at h.
    """
    P = problem.params
    E = np.asarray(P.E)
    H, dx = P.A.shape[0], P.A.shape[1]
    dy = E.shape[1]
    dys = problem.obs_dims
    cy = np.concatenate([[0], np.cumsum(dys)]).astype(int)
    S, Xmap, _, _, _ = primitives(problem)
    nxi = S.shape[0]
    X = [None] + list(Xmap)

    def ymap(i, t):
        rows = slice(cy[i - 1], cy[i])
        M = E[t - 1][rows] @ X[t]
        M[:, dx + H * dx + (t - 1) * dy + cy[i - 1]: dx + H * dx + (t - 1) * dy + cy[i]] += np.eye(dys[i - 1])
        return M

    Zm = np.vstack([X[h]] + [ymap(i, t) for (i, t) in slots_h])
    Cm = np.vstack([ymap(i, t) for (i, t) in sorted(common_labels)] or [np.zeros((0, nxi))])
    Szz = Zm @ S @ Zm.T
    if Cm.shape[0] == 0:
        return Szz
    Szc = Zm @ S @ Cm.T
    Scc = Cm @ S @ Cm.T
    return Szz - Szc @ np.linalg.pinv(Scc, rcond=1e-12, hermitian=True) @ Szc.T
