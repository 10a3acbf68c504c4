"""Scale of `jcco stationary` (first call included, compilation and all; docs/stationary.md):

    python bench/bench_stationary.py            # all three cases
    python bench/bench_stationary.py one_step   # one of: one_step, single, turn

one-step delay n = 10, d_x = 4 (target < 10 s); single controller n = 4, delay 4 (2^12 window
states, < 30 s); turn-based n = 5 (period 5, 2^15 window states per phase, < 30 s).
"""

import argparse
import time

import numpy as np

from jcco_jax.problem import make_problem, time_invariant_problem


def one_step(n=10, dx=4, seed=0):
    rng = np.random.default_rng(seed)
    A = rng.uniform(0.6, 1.1, (dx, dx)) / dx
    B = [rng.uniform(0.5, 1.2, (dx, 1)) * rng.choice([-1, 1], (dx, 1)) for _ in range(n)]
    E = [rng.uniform(0.7, 1.3, (1, dx)) for _ in range(n)]
    return time_invariant_problem(A=A, B=B, E=E, Sigma_0=np.eye(dx), Sigma_obs=[np.eye(1)] * n, Q1=np.eye(dx),
                                  Q2=np.eye(n), Sigma_1=np.eye(dx), baseline={"structure": "one_step_delay"},
                                  alpha=0.05, horizon=2)


def single(n=4, d=4, dx=2, seed=0):
    rng = np.random.default_rng(seed)
    A = rng.uniform(0.6, 1.1, (dx, dx)) / dx
    B = [rng.uniform(0.5, 1.2, (dx, 1))] + [np.zeros((dx, 1))] * (n - 1)
    E = [rng.uniform(0.7, 1.3, (1, dx)) for _ in range(n)]
    return time_invariant_problem(A=A, B=B, E=E, Sigma_0=np.eye(dx), Sigma_obs=[np.eye(1)] * n, Q1=np.eye(dx),
                                  Q2=np.eye(n), Sigma_1=np.eye(dx),
                                  baseline={"structure": "single_controller", "delay": d}, alpha=0.05, horizon=2)


def turn(n=5, dx=2, seed=0):
    rng = np.random.default_rng(seed)
    H = n
    A = rng.uniform(0.6, 1.1, (dx, dx)) / dx
    Bi = [rng.uniform(0.5, 1.2, (dx, 1)) for _ in range(n)]
    E = rng.uniform(0.7, 1.3, (n, dx))
    B = np.zeros((H, dx, n))
    for h in range(H):
        B[h][:, h % n] = Bi[h % n][:, 0]
    rep = lambda M, k=H: np.repeat(np.asarray(M)[None], k, 0)  # noqa: E731
    return make_problem(A=rep(A), B=B, E=rep(E), Sigma_1=np.eye(dx), Sigma_0=rep(np.eye(dx)), Sigma_obs=rep(np.eye(n)),
                        Q1=rep(np.eye(dx), H + 1), Q2=rep(np.eye(n)), obs_dims=[1] * n, control_dims=[1] * n,
                        baseline={"structure": "turn_based"}, alpha=0.05)


CASES = {"one_step": (one_step, 10.0), "single": (single, 30.0), "turn": (turn, 30.0)}

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description="Scale of jcco stationary (first call included).")
    ap.add_argument("cases", nargs="*", metavar="CASE", help=f"cases to run, of {', '.join(CASES)} (default: all)")
    names = ap.parse_args().cases or list(CASES)
    if set(names) - set(CASES):
        ap.error(f"unknown case {sorted(set(names) - set(CASES))[0]!r}: choose from {', '.join(CASES)}")
    t0 = time.perf_counter()
    from jcco_jax.stationary import solve_stationary  # noqa: E402  (import counted separately)
    print(f"import {time.perf_counter() - t0:.2f} s")
    for name in names:
        make, target = CASES[name]
        p = make()
        t = time.perf_counter()
        r = solve_stationary(p)
        dt = time.perf_counter() - t
        print(f"{name:9s} {dt:6.2f} s (target {target:.0f} s)  window states {r.window_states}, period {r.period}, "
              f"total {r.total_cost:.6f}, no sharing {r.no_sharing.total_cost:.6f}, {r.iterations} policy iterations")
