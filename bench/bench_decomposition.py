"""Scale of the decomposition method, and its agreement with exhaustive search.

    python bench/bench_decomposition.py [--csv bench/results/decomposition.csv]

Times the per-time dynamic program on the issue's large instances (warm: the second run,
after compilation) and on the paper-size instances next to the exhaustive search; wall
and CPU seconds (on a shared machine the wall time inflates with the other jobs' load).
Run by hand; never by CI.
"""

from __future__ import annotations

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import jcco_jax  # noqa: E402
from jcco_jax.experiment import random_instance  # noqa: E402
from common import PAPER, timed, timed_cpu, write_csv  # noqa: E402

LARGE = [("one_step_delay", dict(n=10, H=1000)), ("turn_based", dict(n=5, H=200)),
         ("single_controller", dict(n=6, H=200, delay=3))]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--csv", default="bench/results/decomposition.csv")
    ap.add_argument("--skip-large", action="store_true")
    ap.add_argument("--exhaustive-limit", type=int, default=2 ** 21)
    a = ap.parse_args()
    rows = []
    print(f"{'instance':<40}{'k':>6}{'m':>3}{'first s':>9}{'cpu':>7}{'warm s':>8}{'cpu':>7}{'exhaustive s':>13}"
          f"{'|diff|':>9}")
    cases = ([] if a.skip_large else LARGE) + PAPER
    for structure, kw in cases:
        # Section VI-B instances (Q^2 = I, B zero where the structure says), seed 0
        p = random_instance(0, structure, **kw)
        info = jcco_jax.compile_structure(p)
        m = max(len(s) for s in info.slots)
        r1, t1, c1 = timed_cpu(lambda: jcco_jax.decomposition_search(p, info=info))
        r2, t2, c2 = timed_cpu(lambda: jcco_jax.decomposition_search(p, info=info))
        tex, diff = None, None
        if info.n_schedules <= a.exhaustive_limit:
            ex, tex = timed(lambda: jcco_jax.exhaustive_search(p, info=info, progress=False))
            diff = abs(ex.best_total - r2.best_total)
        name = f"{structure} " + " ".join(f"{k}={v}" for k, v in kw.items())
        print(f"{name:<40}{info.n_options:>6}{m:>3}{t1:>9.2f}{c1:>7.2f}{t2:>8.2f}{c2:>7.2f}"
              f"{'' if tex is None else f'{tex:.1f}':>13}{'' if diff is None else f'{diff:.1e}':>9}")
        rows.append(dict(structure=structure, size=kw, options=info.n_options, max_slots=m, first_s=f"{t1:.3f}",
                         first_cpu_s=f"{c1:.3f}", warm_s=f"{t2:.3f}", warm_cpu_s=f"{c2:.3f}",
                         best_total=repr(r2.best_total), exhaustive_s="" if tex is None else f"{tex:.2f}",
                         abs_diff="" if diff is None else f"{diff:.3e}"))
    write_csv(a.csv, rows)
    print(f"wrote {a.csv}")


if __name__ == "__main__":
    main()
