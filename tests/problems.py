"""Random problems for the tests: every named structure, random PN release tables, vector
dimensions, time-varying matrices and singular covariances.

Each problem is written as a ``jcco-problem/1`` file (spelled out, every time listed) in a
directory of the test session, then read by both sides: the library with
``jcco_jax.load_problem``, the reference with its own parser (``reference.parse_problem``),
and the two parses are asserted equal.  Nothing here calls the library's problem builders.
"""

from __future__ import annotations

import atexit
import hashlib
import json
import pathlib
import shutil
import tempfile

import numpy as np

import jcco_jax
import reference as R

_DIR = []


def problem_dir() -> pathlib.Path:
    """The session's directory of problem files (removed at exit)."""
    if not _DIR:
        _DIR.append(pathlib.Path(tempfile.mkdtemp(prefix="jcco-test-problems-")))
        atexit.register(shutil.rmtree, str(_DIR[0]), True)
    return _DIR[0]


def write_and_load(d: dict, directory=None):
    """Write the problem object ``d`` as a file, load it with the library and with the reference's
    parser, assert that both read the same numbers, and register the pair (reference.register).
    Returns the library's problem."""
    text = json.dumps(d)
    path = pathlib.Path(directory or problem_dir()) / (hashlib.sha1(text.encode()).hexdigest()[:16] + ".json")
    path.write_text(text)
    lib = jcco_jax.load_problem(path)
    ref = R.parse_problem(path)
    assert (lib.horizon, lib.agents, tuple(lib.obs_dims), tuple(lib.control_dims)) == \
        (ref.horizon, ref.agents, ref.obs_dims, ref.control_dims)
    assert tuple(lib.alpha) == ref.alpha and [list(r) for r in lib.release] == ref.release
    for name, a, b in zip(ref.params._fields, lib.params, ref.params):
        assert np.array_equal(np.asarray(a), b), name          # the two parses of the file agree
    R.register(lib, ref)
    return lib


def _blocks(M, cuts, axis):
    return [np.take(M, range(cuts[i], cuts[i + 1]), axis=axis).tolist() for i in range(len(cuts) - 1)]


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


def baseline_and_controllers(structure, n, H, *, delay=2, release=None):
    """(the file's ``baseline`` object, may_control(i, h)): whether agent i (1-based) may act
    at h (1-based) under the paper's conditions -- the controller alone, the agent whose turn
    it is, or for a release table an agent whose information at h is all common at h+1."""
    if structure == "release":
        rel = [list(r) for r in release]
        INF = H + 1

        def may_control(i, h):
            if h == H:
                return True
            return max((INF if rel[i - 1][t - 1] is None else rel[i - 1][t - 1]) for t in range(1, h + 1)) <= h + 1
        return {"release": rel}, may_control
    baseline = {"structure": structure}
    if structure == "single_controller":
        baseline["delay"] = delay

    def may_control(i, h):
        if structure == "single_controller":
            return i == 1
        if structure == "turn_based":
            return (h - 1) % n + 1 == i
        return True
    return baseline, may_control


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
    if structure == "release" and release is None:
        release = random_pn_release(rng, n, H)
    baseline, may_control = baseline_and_controllers(structure, n, H, delay=delay, release=release)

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
    cy = np.concatenate([[0], np.cumsum(dys)]).astype(int)
    d = {"format": "jcco-problem/1", "name": f"random {structure}", "horizon": H, "agents": n, "state_dim": dx,
         "obs_dims": dys, "control_dims": dus, "A": A.tolist(),
         "B": [_blocks(B[h], cu, 1) for h in range(H)], "E": [_blocks(E[h], cy, 0) for h in range(H)],
         "Sigma_1": S1.tolist(), "Sigma_0": S0.tolist(),
         "Sigma_obs": [[So[h][cy[i]:cy[i + 1], cy[i]:cy[i + 1]].tolist() for i in range(n)] for h in range(H)],
         "Q1": Q1.tolist(), "Q2": Q2.tolist(), "baseline": baseline,
         "communication": {"cost_per_element": alpha if np.isscalar(alpha) else [float(a) for a in alpha]}}
    return write_and_load(d)
