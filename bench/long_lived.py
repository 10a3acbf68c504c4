"""One process, many solves of varied problems: do the compiled programs, the memory mappings
and the resident memory stay bounded? (run by hand; docs/performance.md, "A long-lived process")

In ONE Python process it solves random problems of varied structures and sizes one after
another, each through one answer type in turn (solve, bounded with a short limit, frontier,
budget, closed loop, stationary, relaxation, policy with Monte Carlo), and every ``--every``
solves prints: solves, wall time, programs compiled (all, and since the library last
cleared JAX's caches), clears, memory mappings (of vm.max_map_count) and resident memory.

    python bench/long_lived.py --solves 300                      # the library's default bound
    python bench/long_lived.py --solves 300 --limit none         # clear only near the mapping limit
    python bench/long_lived.py --solves 300 --unbounded          # never clear (the old behaviour)
    python bench/long_lived.py --solves 300 --cache /tmp/jcco-xla # with the persistent cache
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import jcco_jax  # noqa: E402
from jcco_jax import programs  # noqa: E402
from jcco_jax.search.frontier import budget_search  # noqa: E402

STRUCTURES = ("one_step_delay", "turn_based", "single_controller")
ANSWERS = ("solve", "bounded", "frontier", "budget", "closed_loop", "stationary", "relax", "policy")


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def random_problem(rng, n: int, H: int, dx: int, structure: str):
    A = 0.6 * rng.normal(size=(dx, dx)) / np.sqrt(dx) + 0.4 * np.eye(dx)
    B = np.repeat(rng.normal(size=(1, dx, n)), H, axis=0)
    if structure == "single_controller":              # agent 1 alone controls
        B[:, :, 1:] = 0.0
    if structure == "turn_based":                     # agent (h - 1) mod n + 1 controls at time h
        for h in range(H):
            B[h, :, [i for i in range(n) if i != h % n]] = 0.0
    C = rng.normal(size=(n, dx))
    base = {"structure": structure, "delay": int(rng.integers(2, 4))} if structure == "single_controller" \
        else structure
    return jcco_jax.from_matrices(A, B, C, control_dims=[1] * n, obs_dims=[1] * n, W=np.eye(dx),
                                  V=np.diag(rng.uniform(0.5, 2.0, n)), Q=np.eye(dx), R=np.eye(n), Sigma_1=np.eye(dx),
                                  horizon=H, baseline=base, alpha=list(rng.uniform(0.01, 0.3, n)))


def answer(kind: str, p, limit: float):
    small = p.agents * p.horizon <= 12
    if kind == "solve":
        return jcco_jax.solve(p, time_limit=limit, policy=False)
    if kind == "bounded":
        return jcco_jax.bounded_search(p, time_limit=limit, progress=False)
    if kind == "frontier":
        return jcco_jax.frontier(p, time_limit=limit, progress=False)
    if kind == "budget":
        return budget_search(p, budget=2, time_limit=limit, progress=False)
    if kind == "closed_loop" and small:
        return jcco_jax.closed_loop_solve(p, check_histories=4)
    if kind == "stationary":
        return jcco_jax.solve_stationary(p)
    if kind == "relax" and small:
        return jcco_jax.relax_search(p, steps=10, restarts=2)
    sol = jcco_jax.solve(p, time_limit=limit)              # policy (and Monte Carlo where dense)
    if sol.policy is not None:
        jcco_jax.monte_carlo(p, sol.policy.G_obs, samples=2_000, batch=2_000)
    return sol


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--solves", type=int, default=300)
    ap.add_argument("--every", type=int, default=25, help="print a line every this many solves")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--limit", default="default", help="program limit: a number, 'none', or 'default'")
    ap.add_argument("--cache", default=None, help="use JAX's persistent compilation cache in this folder")
    ap.add_argument("--max-agents", type=int, default=8)
    ap.add_argument("--max-horizon", type=int, default=40)
    ap.add_argument("--max-dx", type=int, default=4)
    ap.add_argument("--time-limit", type=float, default=2.0, help="of each bounded search")
    ap.add_argument("--show-refusals", action="store_true")
    ap.add_argument("--unbounded", action="store_true", help="never clear (the library before the bound)")
    args = ap.parse_args(argv)
    if args.unbounded:                       # the behaviour before jcco_jax.programs: never clear
        programs.set_program_limit(None)
        programs.MAP_SHARE = float("inf")
    elif args.limit != "default":
        programs.set_program_limit(None if args.limit == "none" else int(args.limit))
    if args.cache:
        jcco_jax.enable_compilation_cache(args.cache)
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    block, refused = [], 0
    st = programs.stats()
    print(f"long-lived process: {args.solves} solves, program limit {st.limit}, map share {programs.MAP_SHARE}, "
          f"cache {args.cache or 'off'}, "
          f"vm.max_map_count {st.max_maps}", flush=True)
    print(f"{'solves':>7} {'wall s':>8} {'s/solve':>8} {'compiled':>9} {'live':>6} {'clears':>6} {'maps':>7} "
          f"{'RSS MB':>7} {'refused':>7}", flush=True)
    for k in range(1, args.solves + 1):
        n = int(rng.integers(2, args.max_agents + 1))
        H = int(rng.integers(2, args.max_horizon + 1))
        dx = int(rng.integers(1, args.max_dx + 1))
        structure = STRUCTURES[int(rng.integers(len(STRUCTURES)))]
        s = time.perf_counter()
        try:
            answer(ANSWERS[k % len(ANSWERS)], random_problem(rng, n, H, dx, structure), args.time_limit)
        except jcco_jax.ProblemError as e:
            refused += 1                      # a one-line refusal (a limit named): still a solve call
            if args.show_refusals:
                print(f"  refused ({structure} n={n} H={H} dx={dx}, {ANSWERS[k % len(ANSWERS)]}): {e}", flush=True)
        block.append(time.perf_counter() - s)
        if k % args.every == 0 or k == args.solves:
            st = programs.stats()
            print(f"{k:>7} {time.perf_counter() - t0:>8.0f} {np.mean(block):>8.2f} {st.compiled:>9} {st.live:>6} "
                  f"{st.clears:>6} {st.maps:>7} {rss_mb():>7.0f} {refused:>7}", flush=True)
            block = []
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
