"""Independent exact reference: the Ho-Chu static reduction, solved as a convex QP in NumPy.

Under partial nestedness the optimal linear team strategy of a fixed schedule can be found
by writing each U_{i,h} as a linear function G of the *zero-control* observations
Y^0_{j,t} in agent i's information at h, and minimising the (convex, quadratic) expected
cost over the gains.  Nothing here uses the library's code: only the problem's arrays and its baseline as written
in the file (a named protocol or a release table), from which the release table, the sharing
options and the schedules are derived here from the definitions of
../shared/spec/problem-format.md.

Also here: :func:`policy_cost`, the exact cost of an observation-form strategy;
:func:`closed_loop_costs`, an evaluator of *closed-loop* communication rules (messages that
depend on the common estimate) on the true system, sample by sample, with the team-optimal
controls of the realised message history (dense Gaussian conditioning on the primitive
randomness, a centralized Riccati recursion written here); and
:func:`dense_belief_covariance`.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np


# ----------------------------------------------------------------------------- the spec's definitions


def spec_release(baseline, n, H):
    """Release table (n lists of H entries: 1-based time at which Y_{i,t} becomes common, or None)
    of a baseline object as the spec defines it (problem-format.md, "baseline")."""
    if "release" in baseline:
        return [list(r) for r in baseline["release"]]
    s = baseline["structure"]

    def cap(h):
        return h if h <= H else None

    rows = []
    for i in range(1, n + 1):
        row = []
        for t in range(1, H + 1):
            if s == "one_step_delay":                  # every Y_{i,t} common at t+1
                r = t + 1
            elif s == "one_direction_one_step_delay":  # Y_{1,t} at t; the others at t+1
                r = t if i == 1 else t + 1
            elif s == "single_controller":             # Y_{1,t} at t; the others at t+d
                r = t if i == 1 else t + baseline["delay"]
            elif s == "turn_based":                    # agent i controls at h with (h-1) mod n + 1 = i;
                tau = next(h for h in range(t, t + n) if (h - 1) % n + 1 == i)
                r = tau + 1                            # and shares what is not yet common at h+1
            else:
                raise ValueError(s)
            row.append(cap(r))
        rows.append(row)
    return rows


def problem_release(problem):
    """The reference's release table of ``problem``, from the baseline it was written with."""
    return spec_release(dict(problem.baseline), problem.agents, problem.horizon)


def spec_options(release, n, H):
    """Sharing options (agent, label_time, share_time): t <= h <= H and h before the release
    time of Y_{i,t}; ordered by (share_time, agent, label_time) as the spec's bits are."""
    opts = [(i, t, h) for i in range(1, n + 1) for t in range(1, H + 1)
            for h in range(t, H + 1) if release[i - 1][t - 1] is None or h < release[i - 1][t - 1]]
    return sorted(opts, key=lambda o: (o[2], o[0], o[1]))


def problem_options(problem):
    return spec_options(problem_release(problem), problem.agents, problem.horizon)


def spec_schedules(options):
    """Every open-loop schedule as 0/1 bits (N, k): each Y_{i,t} shared at most once."""
    by_obs = {}
    for k, (i, t, h) in enumerate(options):
        by_obs.setdefault((i, t), []).append(k)
    choices = [[None] + ks for ks in by_obs.values()]
    out = np.zeros((int(np.prod([len(c) for c in choices])), len(options)), int)
    for r, pick in enumerate(itertools.product(*choices)):
        out[r, [k for k in pick if k is not None]] = 1
    return out


def prices(problem, options):
    """Price of each option: the sharing agent's alpha times the observation's dimension."""
    return np.array([problem.alpha[i - 1] * problem.obs_dims[i - 1] for (i, t, h) in options])


def all_schedule_costs(problem):
    """(options, bits (N, k), control costs (N,), total costs (N,)) of every schedule, Ho-Chu."""
    opts = problem_options(problem)
    bits = spec_schedules(opts)
    ctrl = np.array([ho_chu(problem, shares_of(opts, b))[0] for b in bits])
    return opts, bits, ctrl, ctrl + bits @ prices(problem, opts)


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

    labels = information_sets(problem_release(problem), shares, n, H)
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
    # Jacobi scaling first (gains on observations of very different sizes), then least squares
    dscale = np.sqrt(np.abs(np.diag(Hess)))
    dscale[dscale == 0] = 1.0
    g, *_ = np.linalg.lstsq(Hess / np.outer(dscale, dscale), -b / dscale, rcond=1e-13)
    g = g / dscale
    cost = const + 2 * b @ g + g @ Hess @ g
    if channels:
        return float(cost), None
    G0 = np.zeros((H * du, H * dy))
    G0[r_idx, c_idx] = g
    # U = G0 Y^0 = G0 (Y - YB U)  =>  U = (I + G0 YB)^{-1} G0 Y
    G_obs = np.linalg.solve(np.eye(H * du) + G0 @ YB, G0)
    return float(cost), G_obs


def shares_of(options, bits):
    """{(agent, label_time): share_time} of a bit vector; ``options``: the reference's option
    list (:func:`problem_options`; tests assert the library's list is the same)."""
    if hasattr(options, "options"):          # an InfoStructure (tests/test_policy.py still passes one)
        options = [tuple(o) for o in options.options]
    return {(o[0], o[1]): o[2] for b, o in zip(bits, options) if b}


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
    # on square roots (S = L L'): Cov(Z | C) = (Z L)(I - Pi)(Z L)', Pi the projection onto the
    # row space of C L (an SVD of C L, not a pseudo-inverse of C S C', which squares its condition)
    w, V = np.linalg.eigh(S)
    L = V * np.sqrt(np.clip(w, 0, None))
    _, sv, Vt = np.linalg.svd(Cm @ L, full_matrices=False)
    Vr = Vt[sv > 1e-12 * max(sv.max(initial=0), 1e-300)]
    ZL = Zm @ L
    R = ZL - (ZL @ Vr.T) @ Vr
    return R @ R.T


# ----------------------------------------------------------------------------- closed-loop rules


def centralized_riccati(problem):
    """P_h (h = 1..H+1), Lambda_h, K_h (h = 1..H), row h-1: the centralized LQR, U_h = -K_h X_h."""
    P = problem.params
    A, B, Q1, Q2 = (np.asarray(x) for x in (P.A, P.B, P.Q1, P.Q2))
    H = A.shape[0]
    Ps, Lam, K = [None] * (H + 1), [None] * H, [None] * H
    Ps[H] = Q1[H]
    for h in range(H - 1, -1, -1):
        Lam[h] = Q2[h] + B[h].T @ Ps[h + 1] @ B[h]
        K[h] = np.linalg.pinv(Lam[h], hermitian=True) @ B[h].T @ Ps[h + 1] @ A[h]
        Pn = Q1[h] + A[h].T @ Ps[h + 1] @ (A[h] - B[h] @ K[h])
        Ps[h] = 0.5 * (Pn + Pn.T)
    return np.stack(Ps), np.stack(Lam), np.stack(K)


class ClosedLoopSample(NamedTuple):
    """Per-sample control cost, communication cost and the zero-mean control variate
    sum_h 2 W_{0,h}' P_{h+1} (A_h X_h + B_h U_h) (s,) each: control - martingale has the mean
    of control and, for two rules on common random numbers, a far smaller paired variance."""

    control: np.ndarray
    communication: np.ndarray
    martingale: np.ndarray
    history: np.ndarray         # (s,) index into histories: the options each path shared
    histories: list             # the distinct message histories (tuples of options)


def closed_loop_costs(problem, rule, xi):
    """Per-sample costs (:class:`ClosedLoopSample`) of a closed-loop communication rule on the
    true system, for the primitive samples ``xi`` (s, n_xi) (the layout of
    :func:`primitives`: common random numbers make two rules' costs paired samples).

    ``rule(h, xhat, history)`` -> (messages, pick): for the m sample paths that shared the options
    ``history`` (a tuple of (agent, label_time, share_time)) before h, with xhat (m, dx) their
    common estimates E[X_h | C_{h^-}], ``messages`` is a list of candidate messages (each a list
    of options (agent, label_time, h)) and ``pick`` (m,) (or a scalar) the index each path sends.

    The controls are the team-optimal ones for the realised message history (docs/closed_loop.md,
    step 1): U_h = -K_h E[X_h | C_h] + F_h e_h, with e_h agent by agent the innovations of the
    private observations given C_h and F_h block diagonal minimising E||K_h e_x + F e_p||^2 in
    the Lambda_h norm.  C_h: the baseline at h and the shared labels, conditioned on densely (a
    message is a function of C_{h^-}, so conditioning on C_h is Gaussian conditioning on the
    labels it holds); past useful actions are common (partial nestedness and Assumption 3), so
    they enter the common estimate as known.  For a rule that ignores the data, every map is
    linear in xi, and feeding the columns of a square root of Cov(xi) gives the exact expected
    cost (:func:`exact_schedule_cost`).
    """
    P = problem.params
    Q1, Q2 = np.asarray(P.Q1), np.asarray(P.Q2)
    n, H = problem.agents, problem.horizon
    dx = Q1.shape[1]
    dys, dus = problem.obs_dims, problem.control_dims
    dy, du = sum(dys), sum(dus)
    cy = np.concatenate([[0], np.cumsum(dys)]).astype(int)
    cu = np.concatenate([[0], np.cumsum(dus)]).astype(int)
    S, Xmap, Bmap, Ymap, YB = primitives(problem)
    rel = problem_release(problem)
    options = set(problem_options(problem))
    alpha = problem.alpha
    Ps, Lam, K = centralized_riccati(problem)
    xi = np.asarray(xi, float)
    s = len(xi)

    def rows(labels):
        return [(t - 1) * dy + c for (i, t) in labels for c in range(cy[i - 1], cy[i])]

    def condition(T, labels):
        """(gain G with E[T xi | C xi] = G C xi, Cov(T xi | C xi), C) for the labels' Y^0."""
        if not labels:
            return np.zeros((T.shape[0], 0)), T @ S @ T.T, np.zeros((0, S.shape[0]))
        C = Ymap[rows(labels)]
        Sc = C @ S @ C.T
        G = T @ S @ C.T @ np.linalg.pinv(Sc, rcond=1e-12, hermitian=True)
        return G, T @ S @ T.T - G @ C @ S @ T.T, C

    hists = [()]                          # distinct message histories; each sample holds an index
    hid = np.zeros(s, int)
    U = np.zeros((s, H * du))
    comm = np.zeros(s)
    for h in range(1, H + 1):
        base = {(i, t) for i in range(1, n + 1) for t in range(1, h + 1)
                if rel[i - 1][t - 1] is not None and rel[i - 1][t - 1] <= h}
        new_hists, new_hid = [], np.empty(s, int)
        for g, hs in enumerate(hists):                        # h^-: the rule sees E[X_h | C_{h^-}]
            ix = np.flatnonzero(hid == g)
            if not len(ix):
                continue
            G, _, C = condition(Xmap[h - 1], sorted(base | {(i, t) for (i, t, _) in hs}))
            xhat = xi[ix] @ (C.T @ G.T) + U[ix] @ Bmap[h - 1].T
            cands, pick = rule(h, xhat, hs)
            pick = np.broadcast_to(np.asarray(pick, int), (len(ix),))
            for c, m in enumerate(cands):
                m = tuple(sorted(tuple(int(v) for v in o) for o in m))
                for (i, t, sh) in m:
                    if (i, t, sh) not in options or sh != h or any((i, t) == (a, b) for (a, b, _) in hs):
                        raise ValueError(f"rule: option {(i, t, sh)} cannot be shared at {h} after {hs}")
                if len({(i, t) for (i, t, _) in m}) != len(m):
                    raise ValueError(f"rule: one observation shared twice at {h}: {m}")
                sel = ix[pick == c]
                if len(sel):
                    new_hid[sel] = len(new_hists)
                    new_hists.append(hs + m)
                    comm[sel] += sum(alpha[i - 1] * dys[i - 1] for (i, t, _) in m)
        hists, hid = new_hists, new_hid
        for g, hs in enumerate(hists):                        # h^+: team-optimal controls of this history
            ix = np.flatnonzero(hid == g)
            common = sorted(base | {(i, t) for (i, t, _) in hs})
            private = [(i, t) for i in range(1, n + 1) for t in range(1, h + 1) if (i, t) not in common]
            Z = np.vstack([Xmap[h - 1]] + [Ymap[rows([lab])] for lab in private])
            G, Cz, C = condition(Z, common)
            mean = C.T @ G.T                                  # xi -> E[Z^0_h | C_h]
            innov = Z.T - mean                                # xi -> the innovations given C_h
            free, col = [], dx
            for (i, t) in private:                            # agent i's control rows, its own slots
                free += [(r, col + c) for r in range(cu[i - 1], cu[i]) for c in range(dys[i - 1])]
                col += dys[i - 1]
            F = np.zeros((du, Z.shape[0]))
            if free:
                r_i, c_i = np.array(free).T
                g_, *_ = np.linalg.lstsq(Lam[h - 1][np.ix_(r_i, r_i)] * Cz[np.ix_(c_i, c_i)],
                                         -(Lam[h - 1] @ K[h - 1] @ Cz[:dx])[r_i, c_i], rcond=1e-13)
                F[r_i, c_i] = g_
            # U_h = -K_h (E[X^0_h | C_h] + the effect of the past controls) + F_h e_h
            U[ix, (h - 1) * du:h * du] = (xi[ix] @ (innov @ F.T - mean[:, :dx] @ K[h - 1].T)
                                          - U[ix] @ (Bmap[h - 1].T @ K[h - 1].T))
    cost, mart = np.zeros(s), np.zeros(s)
    A, B = np.asarray(P.A), np.asarray(P.B)
    for h in range(H + 1):
        Xh = xi @ Xmap[h].T + U @ Bmap[h].T
        cost += np.einsum("si,ij,sj->s", Xh, Q1[h], Xh)
        if h < H:   # 2 W_{0,h}' P_{h+1} (A_h X_h + B_h U_h): mean zero (W_{0,h} is independent of both)
            Uh = U[:, h * du:(h + 1) * du]
            cost += np.einsum("si,ij,sj->s", Uh, Q2[h], Uh)
            W = xi[:, dx + h * dx: dx + (h + 1) * dx]
            mart += 2 * np.einsum("si,ij,sj->s", W, Ps[h + 1], Xh @ A[h].T + Uh @ B[h].T)
    return ClosedLoopSample(cost, comm, mart, hid, hists)


def primitive_sqrt(problem):
    """L with L L' = Cov(xi): xi = z @ L.T for standard normal z."""
    S = primitives(problem)[0]
    w, V = np.linalg.eigh(S)
    return V * np.sqrt(np.clip(w, 0, None))


def exact_schedule_cost(problem, shared):
    """Exact expected control cost of the constant rule "share ``shared`` (options)" by
    :func:`closed_loop_costs`: its cost is a quadratic form xi' M xi, and the sum over the
    columns of a square root L of Cov(xi) is tr(L' M L) = E[xi' M xi]."""
    shared = tuple(sorted(shared))
    ctrl = closed_loop_costs(problem, lambda h, x, hs: ([[o for o in shared if o[2] == h]], 0),
                                primitive_sqrt(problem).T).control
    return float(ctrl.sum())
