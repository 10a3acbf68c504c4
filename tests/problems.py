"""Random problems for the tests: every named structure, random PN release tables, vector
dimensions, time-varying matrices and singular covariances."""

from __future__ import annotations

import numpy as np

from jcco_jax import make_problem
from jcco_jax.problem import release_table
from jcco_jax.problem import turn_based_controller


def _psd(rng, d, rank=None, scale=1.0):
    rank = d if rank is None else rank
    G = rng.normal(size=(d, rank))
    return scale * (G @ G.T) / max(rank, 1) if rank > 0 else np.zeros((d, d))


def random_pn_release(rng, n, H):
    """A random release table (entries in t..H or None)."""
    rows = []
    for _ in range(n):
        row = []
        for t in range(1, H + 1):
            opts = list(range(t, H + 1)) + [None]
            row.append(opts[rng.integers(len(opts))])
        rows.append(row)
    return rows


def random_problem(rng, structure="one_step_delay", n=2, H=3, dx=1, dys=None, dus=None, *,
                   delay=2, release=None, singular=False, alpha=0.1):
    """A random problem satisfying the paper's conditions.

    For a release table, B_{i,h} is made zero unless agent i's information at h is all
    common at h+1 (which partial nestedness plus Assumption 3 require).
    """
    dys = list(dys or [1] * n)
    dus = list(dus or [1] * n)
    dy, du = sum(dys), sum(dus)
    cu = np.concatenate([[0], np.cumsum(dus)]).astype(int)
    if structure == "release":
        rel = release if release is not None else random_pn_release(rng, n, H)
        baseline = {"release": rel}
        INF = H + 1

        def may_control(i, h):  # 1-based
            if h == H:
                return True
            return max((INF if rel[i - 1][t - 1] is None else rel[i - 1][t - 1]) for t in range(1, h + 1)) <= h + 1
    else:
        baseline = {"structure": structure}
        if structure == "single_controller":
            baseline["delay"] = delay
        rel = [list(r) for r in release_table(structure, H, n, delay)]

        def may_control(i, h):
            if structure == "single_controller":
                return i == 1
            if structure == "turn_based":
                return turn_based_controller(h, n) == i
            return True

    A = rng.uniform(0.6, 1.2, size=(H, dx, dx)) / np.sqrt(dx)
    B = rng.uniform(0.5, 1.2, size=(H, dx, du)) * rng.choice([-1, 1], size=(H, dx, du))
    for h in range(1, H + 1):
        for i in range(1, n + 1):
            if not may_control(i, h):
                B[h - 1][:, cu[i - 1]:cu[i]] = 0.0
    E = rng.uniform(0.7, 1.3, size=(H, dy, dx)) * rng.choice([-1, 1], size=(H, dy, dx))
    if singular:
        S1 = _psd(rng, dx, rank=max(dx - 1, 0) if dx > 1 else 0, scale=2.0)
        S0 = np.stack([_psd(rng, dx, rank=rng.integers(0, dx + 1)) for _ in range(H)])
        So = np.zeros((H, dy, dy))
        cy = np.concatenate([[0], np.cumsum(dys)]).astype(int)
        for h in range(H):
            for i in range(n):
                d = dys[i]
                So[h, cy[i]:cy[i + 1], cy[i]:cy[i + 1]] = _psd(rng, d, rank=rng.integers(0, d + 1))
    else:
        S1 = _psd(rng, dx, scale=2.0) + 0.5 * np.eye(dx)
        S0 = np.stack([_psd(rng, dx) + 0.3 * np.eye(dx) for _ in range(H)])
        So = np.zeros((H, dy, dy))
        cy = np.concatenate([[0], np.cumsum(dys)]).astype(int)
        for h in range(H):
            for i in range(n):
                d = dys[i]
                So[h, cy[i]:cy[i + 1], cy[i]:cy[i + 1]] = _psd(rng, d) + 0.5 * np.eye(d)
    Q1 = np.stack([_psd(rng, dx) + 0.5 * np.eye(dx) for _ in range(H + 1)])
    Q2 = np.stack([_psd(rng, du) + 0.5 * np.eye(du) for _ in range(H)])
    return make_problem(A=A, B=B, E=E, Sigma_1=S1, Sigma_0=S0, Sigma_obs=So, Q1=Q1, Q2=Q2,
                        obs_dims=dys, control_dims=dus, baseline=baseline, alpha=alpha,
                        name=f"random {structure}")
