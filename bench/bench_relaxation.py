"""The relaxation search against the exact optimum, and its scale.

    python bench/bench_relaxation.py [--csv bench/results/relaxation.csv] [--skip-large]

For paper-size instances (one per structure, Section VI-B sampling, seed 1, alpha 0.1):
relaxation search time (first call, compilation included, and warm) against the exhaustive
Theorem 4 search of the same instance, and the gap.  For large instances (k in the
hundreds): the search with both engines against the decomposition's exact optimum.  For
every instance and engine also the warm time of one jitted value-and-gradient of J(w) on the
engine's explicit state (``relaxed_problem`` / ``relaxed_tables``, built once outside the
trace).  ``--progress`` shows the search's bars (on a terminal).
Run by hand; never by CI.
"""

from __future__ import annotations

import argparse

import time

import jax

jax.config.update("jax_enable_x64", True)

import jcco_jax  # noqa: E402
from jcco_jax.relaxation import relaxed_problem, relaxed_tables, relaxed_total_cost  # noqa: E402
from jcco_jax.experiment import random_instance  # noqa: E402
from common import PAPER, timed, write_csv  # noqa: E402

LARGE = [("one_step_delay", dict(n=10, H=50)), ("turn_based", dict(n=5, H=40)),
         ("single_controller", dict(n=4, H=40, delay=3))]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--csv", default="bench/results/relaxation.csv")
    ap.add_argument("--skip-large", action="store_true")
    ap.add_argument("--skip-exhaustive", action="store_true")
    ap.add_argument("--alpha", type=float, default=0.1)
    ap.add_argument("--progress", action="store_true")
    a = ap.parse_args()
    rows = []
    print(f"{'instance':<40}{'k':>6}{'engine':>15}{'first s':>9}{'warm s':>9}{'exact s':>9}"
          f"{'exact method':>14}{'gap':>10}{'grad ms':>9}")
    cases = [(s, kw, True) for s, kw in PAPER] + ([] if a.skip_large else [(s, kw, False) for s, kw in LARGE])
    for structure, kw, small in cases:
        p = random_instance(1, structure, alpha=a.alpha, **kw)
        info = jcco_jax.compile_structure(p)
        if small and not a.skip_exhaustive:
            ex, t_ex = timed(lambda: jcco_jax.exhaustive_search(p, info=info, progress=False))
        else:
            ex, t_ex = timed(lambda: jcco_jax.decomposition_search(p, info=info))
        for engine in ("decomposition", "riccati"):
            r1, t1 = timed(lambda: jcco_jax.relax_search(p, engine=engine, progress=a.progress))
            r2, t2 = timed(lambda: jcco_jax.relax_search(p, engine=engine, progress=a.progress))
            gap = (r2.improved_total - ex.best_total) / abs(ex.best_total)
            state = (relaxed_tables if engine == "decomposition" else relaxed_problem)(p, info)
            vg = jax.jit(jax.value_and_grad(lambda w, s=state: relaxed_total_cost(s, w)))
            w = jax.numpy.full(info.n_options, 0.5)
            jax.block_until_ready(vg(w))
            t = time.perf_counter()
            jax.block_until_ready(vg(w))
            grad_ms = 1e3 * (time.perf_counter() - t)
            name = f"{structure} n={kw['n']} H={kw['H']}"
            print(f"{name:<40}{info.n_options:>6}{engine:>15}{t1:>9.2f}{t2:>9.2f}{t_ex:>9.2f}"
                  f"{ex.method.value:>14}{gap:>10.2e}{grad_ms:>9.2f}")
            rows.append(dict(instance=name, k=info.n_options, engine=engine, first_s=t1, warm_s=t2, exact_s=t_ex,
                             grad_ms=grad_ms,
                             exact_method=ex.method_text, exact_total=ex.best_total, relaxed_total=r2.relaxed_total,
                             rounded_total=r2.rounded_total, improved_total=r2.improved_total, gap=gap,
                             local_search_rounds=r2.rounds, exact_evaluations=r2.evaluations))
    write_csv(a.csv, rows)
    print(f"wrote {a.csv}")


if __name__ == "__main__":
    main()
