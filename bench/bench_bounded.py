"""The bounded search (branch and bound with certified bounds) past the decomposition's reach.

    python bench/bench_bounded.py [--time-limit 60] [--only NAME ...]

Section VI-B random instances (seed 1, alpha 0.1 unless named); prints, per family, the time
to proof or the gap reached at the time limit, nodes, stage values computed and the peak
memory of this process (VmHWM).  First calls: compilation included.
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
from common import peak_rss_mib  # noqa: E402

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jcco_jax  # noqa: E402
import jcco_jax.core.team  # noqa: E402
from jcco_jax.experiment import random_instance  # noqa: E402
from jcco_jax.search.bounded import bounded_search  # noqa: E402

FAMILIES = {
    "osd-n24-H4": dict(structure="one_step_delay", n=24, H=4),
    "osd-n40-H10": dict(structure="one_step_delay", n=40, H=10),
    "osd-n100-H5": dict(structure="one_step_delay", n=100, H=5),
    "osd-n30-H4-dx3": dict(structure="one_step_delay", n=30, H=4, dx=3),
    "sc-n4-d9-H24": dict(structure="single_controller", n=4, H=24, delay=9),
    "tb-n8-H24": dict(structure="turn_based", n=8, H=24),
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--time-limit", type=float, default=60.0)
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--alpha", type=float, default=0.1)
    a = ap.parse_args()
    for name, kw in FAMILIES.items():
        if a.only and name not in a.only:
            continue
        t0 = time.perf_counter()
        p = random_instance(a.seed, alpha=a.alpha, **kw)
        info = jcco_jax.compile_structure(p)
        r, st = bounded_search(p, info=info, time_limit=a.time_limit, progress=False)
        gap = (r.best_total - r.lower_bound) / r.best_total
        print(f"{name:16s} k={info.n_options:5d} m={jcco_jax.core.team.max_slots(info):3d} "
              f"J={r.best_total:.6f} lower={r.lower_bound:.6f} gap={gap:.2e} proven={r.proven_optimal} "
              f"search {r.seconds:.1f} s (wall {time.perf_counter() - t0:.1f} s) nodes={st.nodes} "
              f"stage values={st.stage_evaluations} comps={st.closed_components}/"
              f"{st.components} stopped={st.stopped} peak {peak_rss_mib():.0f} MiB", flush=True)


if __name__ == "__main__":
    main()
