"""The blocked eliminations (``jcco_jax._numerics.elimination_panel``): from order
``BLOCKED_MIN`` on, psd_solve, the stage oracle's conditioning and the CIB filter's update
run b pivots at a time.  Checked against NumPy's pseudo-inverse (an independent oracle) and
against the one-pivot-at-a-time loops they replace, on singular, duplicated and ill-scaled
matrices, values and gradients.  Each comparison also asserts which path ran: a spy on the
blocked function counts its traces (of a matrix of order >= BLOCKED_MIN) on the blocked
side and none on the one-pivot side, so a blocked path that is never taken fails."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jcco_jax._numerics as nm
import jcco_jax.core.filter as filt
import jcco_jax.search.stage as stage

N = 140            # above BLOCKED_MIN, and not a multiple of the block (padding)


def _unblocked(monkeypatch):
    for mod in (nm, filt, stage):
        monkeypatch.setattr(mod, "BLOCKED_MIN", 10 ** 9)


def _spy(monkeypatch, mod, name):
    """Replace ``mod.name`` (a blocked elimination, looked up at trace time) by a wrapper
    that records the order of the matrix it eliminates at each trace; returns that list.
    Callers jit a fresh lambda each time, so that a trace cached by an earlier test (or an
    earlier case of this one) cannot hide the call."""
    real, seen = getattr(mod, name), []

    def spy(S, *a, **k):
        seen.append(S.shape[0])
        return real(S, *a, **k)

    monkeypatch.setattr(mod, name, spy)
    return seen


def _psd(rng, n, rank, scale=1.0):
    G = rng.normal(size=(n, rank)) * np.exp(scale * rng.normal(size=(n, 1)))
    M = G @ G.T
    M[3], M[:, 3] = M[5], M[5]              # a duplicated row and column ...
    M[3, 3] = M[5, 5]
    M[7], M[:, 7] = 0.0, 0.0                # ... and a zero one
    return M


@pytest.mark.parametrize("rank,scale", [(N, 0.0), (N - 25, 0.0), (N, 2.0), (60, 1.0)])
def test_blocked_psd_solve_minimises(rng, rank, scale, monkeypatch):
    assert N >= nm.BLOCKED_MIN
    seen = _spy(monkeypatch, nm, "_psd_solve_blocked")
    M = _psd(rng, N, rank, scale)
    b = M @ rng.normal(size=(N, 2))         # in the range of M
    x = np.asarray(jax.jit(lambda M, b: nm.psd_solve(M, b))(jnp.asarray(M), jnp.asarray(b)))
    assert seen and all(n >= nm.BLOCKED_MIN for n in seen), seen        # the blocked path ran
    seen.clear()
    val = lambda x: np.trace(x.T @ M @ x) / 2 - np.trace(b.T @ x)
    ref = np.linalg.pinv(M, rcond=1e-12) @ b
    assert abs(val(x) - val(ref)) <= 1e-9 * abs(val(ref))
    assert np.linalg.norm(M @ x - b) <= 1e-8 * np.linalg.norm(b)         # the solution itself, not only its value
    _unblocked(monkeypatch)
    x1 = np.asarray(jax.jit(lambda M, b: nm.psd_solve(M, b))(jnp.asarray(M), jnp.asarray(b)))
    assert not seen                                                      # ... and here the one-pivot loop
    assert abs(val(x) - val(x1)) <= 1e-11 * abs(val(ref))


@pytest.mark.parametrize("s", [1e-13, 1e3, 1e13])
def test_blocked_psd_solve_is_scale_free(rng, s, monkeypatch):
    """M and b times s: the blocked solution is the same to rounding (1e-13 of NumPy's on a
    well-conditioned matrix; on an ill-scaled one, cond 1e7-1e10, within 1e-9 of its own
    solution at scale 1).  The panel updates the pivot row as S[k] (1 + (1/p - 1)), which
    loses 1/p where p is far above 1: before the matrix was scaled to unit diagonal, the
    errors were 1e-12 at s = 1e3 and 8e-3 at 1e13 (2e-3 on the ill-scaled matrix)."""
    seen = _spy(monkeypatch, nm, "_psd_solve_blocked")
    solve = lambda M, b: np.asarray(jax.jit(lambda M, b: nm.psd_solve(M, b))(jnp.asarray(M), jnp.asarray(b)))
    G = rng.normal(size=(N, N))
    M, b = G @ G.T / N + np.eye(N), rng.normal(size=(N, 2))
    ref = np.linalg.solve(M, b)
    assert np.max(np.abs(solve(s * M, s * b) - ref)) <= 1e-13 * np.max(np.abs(ref)), s
    M, b = _psd(rng, N, N, 2.0) + 1e-3 * np.eye(N), rng.normal(size=(N, 2))
    x1 = solve(M, b)
    assert np.max(np.abs(solve(s * M, s * b) - x1)) <= 1e-9 * np.max(np.abs(x1)), s
    assert len(seen) == 3 and all(k == N for k in seen)


def _schur(S, ks):
    ks = sorted(set(ks))
    P = S[:, ks]
    return S - P @ np.linalg.pinv(S[np.ix_(ks, ks)], rcond=1e-12, hermitian=True) @ P.T


def test_blocked_condition_is_gaussian_conditioning(rng, monkeypatch):
    S = _psd(rng, N, N - 10)
    comps = rng.integers(0, N, size=90)
    comps[:4] = [3, 5, 7, 11]               # duplicate, its copy, the zero row
    comps[50] = comps[49]                    # a component twice
    on = (rng.uniform(size=90) < 0.7).astype(float)
    on[:4] = 1.0
    seen = _spy(monkeypatch, stage, "_condition_blocked")
    C = np.asarray(jax.jit(lambda *a: stage.condition(*a))(jnp.asarray(S), jnp.asarray(comps), jnp.asarray(on)))
    assert seen == [N] and N >= nm.BLOCKED_MIN                           # the blocked path ran
    seen.clear()
    ref = _schur(S, [int(k) for k, o in zip(comps, on) if o])
    assert np.max(np.abs(C - ref)) <= 1e-9 * np.max(np.abs(S))
    _unblocked(monkeypatch)
    C1 = np.asarray(jax.jit(lambda *a: stage.condition(*a))(jnp.asarray(S), jnp.asarray(comps), jnp.asarray(on)))
    assert not seen
    assert np.max(np.abs(C - C1)) <= 1e-11 * np.max(np.abs(S))


def _filter_update(S, TS, w, ref, n_m):
    Sp, X, G = filt._condition_on(S, w, ref, n_m, TS, with_gain=True)
    return Sp, X, G


def test_blocked_filter_update_values_and_gradients(rng, monkeypatch):
    n, n_m = N + 10, N                       # components from n_m on are never measured
    S = _psd(rng, n, n - 5)
    TS = rng.normal(size=(n, 30))
    w = rng.uniform(size=n)
    w[:10] = 1.0
    w[10:20] = 0.0
    ref = rng.uniform(0.5, 2.0, size=n)
    args = [jnp.asarray(a) for a in (S, TS, w, ref)]

    def loss(w, S, TS, ref):
        Sp, X, G = _filter_update(S, TS, w, ref, n_m)
        return jnp.sum(Sp * S) + jnp.sum(X * TS) + jnp.sum(G)

    def run():
        f = jax.jit(lambda S, TS, w, ref: _filter_update(S, TS, w, ref, n_m))
        out = [np.asarray(o) for o in f(*args)]
        grad = np.asarray(jax.jit(jax.grad(loss))(args[2], args[0], args[1], args[3]))
        return out, grad

    seen = _spy(monkeypatch, filt, "_condition_blocked")
    (Sp, X, G), g = run()
    assert seen and all(k == n >= nm.BLOCKED_MIN for k in seen), seen  # values and gradients: blocked
    seen.clear()
    # exact measurements (weight 1) condition like NumPy's Schur complement where the rest are 0
    w01 = (w > 0.5).astype(float)
    Sp01 = np.asarray(jax.jit(lambda S, w: filt._condition_on(S, w, args[3], n_m)[0])(args[0], jnp.asarray(w01)))
    assert seen == [n]
    ref01 = _schur(S, [k for k in range(n_m) if w01[k]])
    assert np.max(np.abs(Sp01 - ref01)) <= 1e-9 * np.max(np.abs(S))
    _unblocked(monkeypatch)
    seen.clear()
    (Sp1, X1, G1), g1 = run()
    assert not seen
    for a, b in ((Sp, Sp1), (X, X1), (G, G1), (g, g1)):
        assert np.max(np.abs(a - b)) <= 1e-10 * max(np.max(np.abs(b)), 1e-300)
    assert np.max(np.abs(g)) > 0


def _reference_stage_value(data, h, mask):
    """f_h(mask) in NumPy: Sigma_h conditioned on the shared slots' components by a
    pseudo-inverse Schur complement, then the stage problem by a pseudo-inverse."""
    S = np.asarray(data.Sigma[h])
    comp, on = np.asarray(data.comp[h]), np.asarray(data.comp_on[h])
    ks = sorted({int(c) for b in range(len(mask)) if mask[b] for c, o in zip(comp[b], on[b]) if o})
    if ks:
        P = S[:, ks]
        S = S - P @ np.linalg.pinv(S[np.ix_(ks, ks)], rcond=1e-10, hermitian=True) @ P.T
    Lam, K = np.asarray(data.Lam[h]), np.asarray(data.K[h])
    fr, fc, fon = (np.asarray(x[h]) for x in (data.fr, data.fc, data.fon))
    dx = K.shape[1]
    Hq = Lam[np.ix_(fr, fr)] * np.outer(fon, fon) * S[np.ix_(fc, fc)]
    bq = np.sum((Lam @ K)[fr] * S[:dx, fc].T, axis=1) * fon
    f = -np.linalg.pinv(Hq, rcond=1e-10, hermitian=True) @ bq
    return float(np.vdot(Lam @ K @ S[:dx, :dx], K) + f @ Hq @ f + 2 * bq @ f)


@pytest.mark.parametrize("n", [40, N])
def test_stage_values_of_dense_masks_against_numpy(rng, n, monkeypatch):
    """Stage values where most slots are shared (the blocked conditioning's rounding in the
    known components' rows, taken for information by the stage problem's pivot rule, gave
    values like -8409 for 0.0186 before those rows were zeroed).  At n = N, Z_h's order is
    past BLOCKED_MIN and the blocked conditioning is the one that ran (a spy); at n = 40 the
    one-pivot loop."""
    from problems import random_problem
    p = random_problem(rng, "one_step_delay", n=n, H=2, dx=3)
    _, data = stage.stage_data(p)
    m = data.comp.shape[1]
    masks = (rng.uniform(size=(24, m)) < rng.uniform(0.2, 0.95, size=(24, 1))).astype(float)
    hs = np.arange(24) % 2
    seen = _spy(monkeypatch, stage, "_condition_blocked")
    v = np.asarray(jax.jit(lambda *a: stage.stage_values(*a))(data, jnp.asarray(hs), jnp.asarray(masks)))
    nZ = data.Sigma.shape[-1]
    assert seen == ([nZ] if n == N else []), (seen, nZ)
    assert (nZ >= nm.BLOCKED_MIN) == (n == N)
    ref = np.array([_reference_stage_value(data, h, mk) for h, mk in zip(hs, masks)])
    assert np.all(ref > 0)
    np.testing.assert_allclose(v, ref, rtol=1e-7)
