"""The bounded search's certificates at the sizes where its perspective machinery runs,
against the decomposition's exact optimum.

    python bench/audit_bounded.py [--seeds 0 60] [--time-limit 60]

One-step-delay instances of 13-15 agents, H = 2-3 (``random_family_instance`` of
bench_bounded.py; every other one at one low price drawn in 0.002-0.05, the others with the
family's per-agent prices), small enough for the decomposition (2^15 sets a stage) and
large enough for the perspective bound's components (more than 12 variables), its children's
bounds and fixed-out variables (docs/bounded.md, "Bounds for the children").  Each runs
``bounded_search(perspective=True)`` twice: with the default operators and with the
structured ones forced (the dense work made to look infinite; docs/bounded.md, "The
structured perspective oracle").  A violation is a lower bound above the optimum (1e-12
relative), a best total below it (1e-9), or "proven" with a total off the optimum (1e-9).
Prints every fifth instance and every violation, then the counts.  Run by hand; never by CI.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import jcco_jax  # noqa: E402
import jcco_jax.search.bounded.setup as setup_mod  # noqa: E402
from bench_bounded import random_family_instance  # noqa: E402
from jcco_jax.search.bounded import bounded_search  # noqa: E402


def instance(seed: int):
    rng = np.random.default_rng(seed)
    n, H = int(rng.integers(13, 16)), int(rng.integers(2, 4))
    price = float(np.exp(rng.uniform(np.log(0.002), np.log(0.05)))) if seed % 2 else None
    return random_family_instance(seed, "one_step_delay", n, H, price=price), n, H, price


def violations(r, opt: float) -> list:
    out = []
    if r.lower_bound > opt + 1e-12 * abs(opt):
        out.append("lower bound above the optimum")
    if r.best_total < opt - 1e-9 * abs(opt):
        out.append("best total below the optimum")
    if r.proven_optimal and abs(r.best_total - opt) > 1e-9 * abs(opt):
        out.append("proven, but not the optimum")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs=2, default=[0, 60], metavar=("FIRST", "END"))
    ap.add_argument("--time-limit", type=float, default=60.0)
    args = ap.parse_args()
    dense_work = setup_mod._dense_work
    runs = bad = proven = 0
    t0 = time.perf_counter()
    for seed in range(*args.seeds):
        p, n, H, price = instance(seed)
        opt = jcco_jax.decomposition_search(p).best_total
        for form in ("default", "structured"):
            setup_mod._dense_work = (lambda data: np.inf) if form == "structured" else dense_work
            try:
                r, st = bounded_search(p, time_limit=args.time_limit, progress=False, perspective=True)
            finally:
                setup_mod._dense_work = dense_work
            found = violations(r, opt)
            runs, bad, proven = runs + 1, bad + bool(found), proven + bool(r.proven_optimal)
            if found or seed % 5 == 0:
                print(f"seed {seed} n={n} H={H} price={'per agent' if price is None else f'{price:.4f}'} {form}: "
                      f"optimum {opt:.9f} J {r.best_total:.9f} lower {r.lower_bound:.9f} proven={r.proven_optimal} "
                      f"bounds={st.perspective_bounds} {'; '.join(found) or 'ok'}", flush=True)
    print(f"{runs} runs, {proven} proven, {bad} with a violation, {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
