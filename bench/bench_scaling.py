"""Scaling curves: Theorem 4 cost per schedule against H, n and d_x; the decomposition's time
against H and n; peak memory against k; compile time against run time.

    python bench/bench_scaling.py [--out bench/results] [--quick]

Prints tables, writes scaling.csv and scaling.png.  Instances: Section VI-B sampling
(seed 1), one-step delay unless stated.  Peak memory is the peak RSS (VmHWM) of a fresh process per point.
Run by hand; never by CI.
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import jcco_jax  # noqa: E402
from jcco_jax.experiment import random_instance  # noqa: E402
from jcco_jax._numerics import as_jax  # noqa: E402
from jcco_jax.schedule import batched_control_cost  # noqa: E402
from common import write_csv  # noqa: E402


def per_schedule(structure, n, H, dx, batch=4096):
    p = random_instance(1, structure, n=n, H=H, dx=dx, dy=1, du=1)
    info = jcco_jax.compile_structure(p)
    params, layout = as_jax(p.params), as_jax(info.layout)
    rng = np.random.default_rng(0)
    bits = jcco_jax.relaxation.round_weights(info, rng.uniform(size=(batch, info.n_options))).astype(np.float64)
    t = time.perf_counter()
    f = batched_control_cost.lower(params, layout, bits).compile()
    t_compile = time.perf_counter() - t
    f(params, layout, bits).block_until_ready()
    reps, t = 0, time.perf_counter()
    while time.perf_counter() - t < 1.5:
        f(params, layout, bits).block_until_ready()
        reps += 1
    t_run = (time.perf_counter() - t) / reps
    return info.n_options, t_compile, t_run / batch


def decomposition_time(structure, n, H):
    p = random_instance(1, structure, n=n, H=H)
    info = jcco_jax.compile_structure(p)
    t = time.perf_counter()
    jcco_jax.decomposition_search(p, info=info)
    first = time.perf_counter() - t
    t = time.perf_counter()
    jcco_jax.decomposition_search(p, info=info)
    return info.n_options, first, time.perf_counter() - t


PEAK = """
import jax, sys
jax.config.update("jax_enable_x64", True)
import jcco_jax
from jcco_jax.experiment import random_instance
method, n, H = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
p = random_instance(1, "one_step_delay", n=n, H=H)
info = jcco_jax.compile_structure(p)
(jcco_jax.exhaustive_search(p, progress=False) if method == "exhaustive"
    else jcco_jax.decomposition_search(p))
# VmHWM: this process's peak RSS (ru_maxrss would inherit the parent's value across fork)
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM")][0].split()[1]
print(info.n_options, hwm)
"""


def peak_memory(method, n, H):
    out = subprocess.run([sys.executable, "-c", PEAK, method, str(n), str(H)], capture_output=True, text=True,
                         check=True).stdout.split()
    return int(out[0]), int(out[1]) / 1024.0  # MiB (ru_maxrss is KiB on Linux)


def plot(rows, path):
    """Three panels: Theorem 4 cost per schedule, decomposition time, peak memory, against k."""
    from matplotlib.figure import Figure
    fig = Figure(figsize=(12, 3.8))
    axs = fig.subplots(1, 3)
    for ax, prefix, ylab in ((axs[0], "theorem4", "us per schedule"), (axs[1], "decomposition", "warm s"),
                             (axs[2], "peak memory", "peak RSS MiB")):
        for c in dict.fromkeys(r["curve"] for r in rows if r["curve"].startswith(prefix)):
            rs = [r for r in rows if r["curve"] == c]
            x = [r["k"] for r in rs]
            y = [r["peak_mib"] if prefix == "peak memory" else r["seconds"] * (1e6 if prefix == "theorem4" else 1)
                 for r in rs]
            ax.plot(x, y, "o-", label=c)
        ax.set_xscale("log")
        ax.set_xlabel("k (sharing options)")
        ax.set_ylabel(ylab)
        ax.legend(fontsize=7)
    fig.savefig(path, dpi=120, bbox_inches="tight")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="bench/results")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--memory-only", action="store_true")
    ap.add_argument("--plot-only", metavar="CSV", help="only redraw scaling.png from a CSV of this script")
    a = ap.parse_args()
    if a.plot_only:
        rows = [{k: (float(v) if k in ("k", "seconds", "peak_mib", "compile_s") and v != "" else v)
                 for k, v in r.items()} for r in csv.DictReader(open(a.plot_only))]
        os.makedirs(a.out, exist_ok=True)
        plot(rows, os.path.join(a.out, "scaling.png"))
        return
    rows = []
    Hs = [4, 8, 16] if a.quick else [4, 8, 16, 32, 64]
    ns = [2, 3, 4] if a.quick else [2, 3, 4, 6, 8]
    dxs = [1, 2, 4] if a.quick else [1, 2, 4, 8]
    if a.memory_only:
        Hs = ns = dxs = []
    print(f"{'curve':<26}{'value':>7}{'k':>7}{'compile s':>11}{'us/schedule':>13}")
    for name, vals, mk in (("theorem4 vs H (n=3)", Hs, lambda v: ("one_step_delay", 3, v, 1)),
                           ("theorem4 vs n (H=7)", ns, lambda v: ("one_step_delay", v, 7, 1)),
                           ("theorem4 vs d_x (n=3,H=7)", dxs, lambda v: ("one_step_delay", 3, 7, v))):
        for v in vals:
            k, tc, ts = per_schedule(*mk(v))
            print(f"{name:<26}{v:>7}{k:>7}{tc:>11.2f}{ts * 1e6:>13.2f}")
            rows.append(dict(curve=name, value=v, k=k, compile_s=tc, seconds=ts, peak_mib=""))
    print(f"\n{'curve':<26}{'value':>7}{'k':>7}{'first s':>11}{'warm s':>13}")
    dHs = [] if a.memory_only else [100, 200, 400] if a.quick else [100, 200, 400, 800, 1600]
    dns = [] if a.memory_only else [2, 4, 6] if a.quick else [2, 4, 6, 8, 10, 12]
    for name, vals, mk in (("decomposition vs H (n=5)", dHs, lambda v: ("one_step_delay", 5, v)),
                           ("decomposition vs n (H=100)", dns, lambda v: ("one_step_delay", v, 100))):
        for v in vals:
            k, t1, t2 = decomposition_time(*mk(v))
            print(f"{name:<26}{v:>7}{k:>7}{t1:>11.2f}{t2:>13.2f}")
            rows.append(dict(curve=name, value=v, k=k, compile_s=t1 - t2, seconds=t2, peak_mib=""))
    print(f"\n{'peak memory':<26}{'H':>7}{'k':>7}{'MiB':>11}")
    mem = [("exhaustive", 3, H) for H in ([3, 5] if a.quick else [3, 5, 7])] + \
          [("decomposition", 10, H) for H in ([10, 100] if a.quick else [10, 100, 1000])]
    for method, n, H in mem:
        k, mib = peak_memory(method, n, H)
        print(f"{method + f' (n={n})':<26}{H:>7}{k:>7}{mib:>11.0f}")
        rows.append(dict(curve=f"peak memory {method}", value=H, k=k, compile_s="", seconds="", peak_mib=mib))
    os.makedirs(a.out, exist_ok=True)
    path = os.path.join(a.out, "scaling.csv")
    write_csv(path, rows)
    plot(rows, os.path.join(a.out, "scaling.png"))
    print(f"wrote {path} and scaling.png")


if __name__ == "__main__":
    main()
