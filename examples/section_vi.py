"""Reproduce the paper's Section VI-B experiments end to end (exact optima for all 160
configurations, results.csv, problem files and Figures 1 and 2).

    python examples/section_vi.py [OUT_DIR]          # default: out/section_vi

The same as `jcco experiment --out OUT_DIR`.
"""

import sys
import time

import numpy as np

from jcco_jax.experiment import run_experiment

out = sys.argv[1] if len(sys.argv) > 1 else "out/section_vi"
t = time.perf_counter()
rows = run_experiment(out)
print(f"{len(rows)} exact optima in {time.perf_counter() - t:.1f} s -> {out}/results.csv, figure1.png, figure2.png")
print(f"\n{'structure':<32}{'alpha':>6}{'control':>10}{'comm.':>8}{'total':>9}{'shared':>8}")
for s in dict.fromkeys(r.structure for r in rows):
    for a in dict.fromkeys(r.alpha for r in rows):
        rs = [r for r in rows if r.structure == s and r.alpha == a]
        print(f"{s:<32}{a:>6g}{np.mean([r.control_cost for r in rs]):>10.3f}"
              f"{np.mean([r.communication_cost for r in rs]):>8.3f}{np.mean([r.total_cost for r in rs]):>9.3f}"
              f"{np.mean([r.shared_elements for r in rs]):>8.1f}")
