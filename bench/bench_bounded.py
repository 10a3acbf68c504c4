"""The bounded search (branch and bound with certified bounds) past the decomposition's reach.

    python bench/bench_bounded.py [--time-limit 60] [--only NAME ...]
    python bench/bench_bounded.py --random N [--time-limit 60] [--only NAME ...] [--seed S] [--set random|scale]
                                  [--settings '{"stall_grow": 0}']

Default: Section VI-B random instances (seed 1, alpha 0.1 unless named); prints, per family,
the time to proof or the gap reached at the time limit, nodes, stage values computed and the
peak memory of this process (VmHWM).  First calls: compilation included.

``--random N``: N instances per family that are NOT the bench's (``random_family_instance``:
dynamics with off-diagonal coupling, d_x drawn in 1..3, one price per agent log-uniform in
[0.005, 1], seeds S, S+1, ...), each family in its own process; prints one line per instance
and, per family, the proven count, the worst and median certified gap, the median and worst
search time and the family's peak memory (VmHWM of its process); ``--set scale``: the seven
families of the next scale (one-step delay n = 300 and 1000, single controller n = 60 and
H = 60, turn-based 16 x 48 and 12 x 36) instead, timed from the call.  ``perspective`` counts the
perspective bounds computed (docs/bounded.md); ``--settings``: the search's ``Settings`` fields
as JSON (the same instances under another setting, side by side).
"""

import argparse
import json
import os
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
from common import peak_rss_mib  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jcco_jax  # noqa: E402
from jcco_jax.certificate import relative_gap  # noqa: E402
import jcco_jax.core.team  # noqa: E402
from jcco_jax.experiment import random_instance  # noqa: E402
from jcco_jax.problem import turn_based_controller  # noqa: E402
from jcco_jax.search.bounded import Settings, bounded_search  # noqa: E402

FAMILIES = {
    "osd-n24-H4": dict(structure="one_step_delay", n=24, H=4),
    "osd-n40-H10": dict(structure="one_step_delay", n=40, H=10),
    "osd-n100-H5": dict(structure="one_step_delay", n=100, H=5),
    "osd-n30-H4-dx3": dict(structure="one_step_delay", n=30, H=4, dx=3),
    "sc-n4-d9-H24": dict(structure="single_controller", n=4, H=24, delay=9),
    "tb-n8-H24": dict(structure="turn_based", n=8, H=24),
}


#: the issue's aims: one-step delay n <= 100, H <= 10; overlapping windows n <= 4, delay 9 / n <= 8
RANDOM_FAMILIES = {
    "osd-n100-H10": dict(structure="one_step_delay", n=100, H=10),
    "osd-n40-H10": dict(structure="one_step_delay", n=40, H=10),
    "sc-n4-d9-H24": dict(structure="single_controller", n=4, H=24, delay=9),
    "tb-n8-H24": dict(structure="turn_based", n=8, H=24),
}


#: the next scale and its aims (60 s limit, a 2-core CPU): one-step delay proven at n = 300, H = 4 and
#: n = 100, H = 10, d_x = 4; the rest proven or within 0.01 %
SCALE_FAMILIES = {
    "osd-n300-H4": dict(structure="one_step_delay", n=300, H=4),
    "osd-n100-H10-dx4": dict(structure="one_step_delay", n=100, H=10, dx=4),
    "osd-n1000-H2": dict(structure="one_step_delay", n=1000, H=2),
    "sc-n60-d6-H12": dict(structure="single_controller", n=60, H=12, delay=6),
    "sc-n12-d4-H60": dict(structure="single_controller", n=12, H=60, delay=4),
    "tb-n16-H48": dict(structure="turn_based", n=16, H=48),
    "tb-n12-H36-dx2": dict(structure="turn_based", n=12, H=36, dx=2),
}
#: agents with state of their own (d_x above the agents' count): where the state adds to the
#: perspective bound's separable part (docs/bounded.md, "The state's part")
LOCAL_FAMILIES = {
    "osd-n20-H10-dx24": dict(structure="one_step_delay", n=20, H=10, dx=24),
    "osd-n30-H8-dx40": dict(structure="one_step_delay", n=30, H=8, dx=40),
    "osd-n40-H6-dx48": dict(structure="one_step_delay", n=40, H=6, dx=48),
}
FAMILY_SETS = {"random": RANDOM_FAMILIES, "scale": SCALE_FAMILIES, "local": LOCAL_FAMILIES}


def random_family_instance(seed: int, structure: str, n: int, H: int, delay: int = 2, dx=None, price=None):
    """A random instance unlike the bench's: A with off-diagonal coupling (spectral radius
    drawn in 0.8..1.1), d_x drawn in 1..3 unless given, B, E normal (B zero where the
    structure lets an agent not act), observation noise variances in 0.2..2, one price per
    agent log-uniform in [0.005, 1] (drawn, then replaced by ``price`` for every agent if
    given: the same system)."""
    rng = np.random.default_rng(10_000 + seed)
    dx = int(rng.integers(1, 4)) if dx is None else dx
    A = np.empty((H, dx, dx))
    base = rng.normal(size=(dx, dx))
    for h in range(H):
        M = base + 0.3 * rng.normal(size=(dx, dx))
        A[h] = M * rng.uniform(0.8, 1.1) / max(np.max(np.abs(np.linalg.eigvals(M))), 1e-9)
    B = rng.normal(size=(H, dx, n))
    for h in range(1, H + 1):
        for i in range(1, n + 1):
            if (structure == "single_controller" and i != 1) or \
                    (structure == "turn_based" and turn_based_controller(h, n) != i):
                B[h - 1][:, i - 1] = 0.0
    E = rng.normal(size=(H, n, dx))

    def psd(d, eps):
        G = rng.normal(size=(d, d))
        return G @ G.T / d + eps * np.eye(d)

    So = np.stack([np.diag(rng.uniform(0.2, 2.0, size=n)) for _ in range(H)])
    baseline = {"structure": structure}
    if structure == "single_controller":
        baseline["delay"] = delay
    return jcco_jax.make_problem(
        A=A, B=B, E=E, Sigma_1=psd(dx, 0.5), Sigma_0=np.stack([psd(dx, 0.1) for _ in range(H)]), Sigma_obs=So,
        Q1=np.stack([psd(dx, 0.5) for _ in range(H + 1)]), Q2=np.stack([np.diag(rng.uniform(0.5, 1.5, size=n))
                                                                         for _ in range(H)]),
        obs_dims=[1] * n, control_dims=[1] * n, baseline=baseline,
        alpha=[float(x) if price is None else float(price)
               for x in np.exp(rng.uniform(np.log(0.005), np.log(1.0), size=n))],
        name=f"random {structure} n={n} H={H} dx={dx} seed={seed}" + ("" if price is None else f" price={price:g}"))


def random_family(name: str, count: int, seed: int, time_limit: float, price=None, dx=None,
                  settings: Settings = Settings()) -> None:
    """One family's instances (in this process) and its summary line; the time is the
    call's wall time (preparation and compilation included), the limit's measure."""
    gaps, times, proven = [], [], 0
    families = {**RANDOM_FAMILIES, **SCALE_FAMILIES, **LOCAL_FAMILIES}
    for k in range(count):
        kw = dict(families[name], price=price)
        if dx is not None:
            kw["dx"] = dx
        p = random_family_instance(seed + k, **kw)
        t0 = time.perf_counter()
        r, st = bounded_search(p, time_limit=time_limit, progress=False, settings=settings)
        r = r._replace(seconds=time.perf_counter() - t0)
        gap = relative_gap(r.lower_bound, r.best_total)        # the certified gap, proven or not
        gaps.append(gap)
        times.append(r.seconds)
        proven += bool(r.proven_optimal)
        print(f"  {p.name:45s} J={r.best_total:.6f} gap={gap:.2e} proven={r.proven_optimal} "
              f"{r.seconds:.1f} s nodes={st.nodes} perspective={st.perspective_bounds} dual tree={st.dual_tree_nodes} "
              f"stopped={st.stopped}",
              flush=True)
    print(f"{name:14s} proven {proven}/{count}  gap worst {max(gaps):.2e} median {np.median(gaps):.2e}  "
          f"time median {np.median(times):.1f} s worst {max(times):.1f} s (limit {time_limit:g})  "
          f"peak {peak_rss_mib():.0f} MiB", flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--time-limit", type=float, default=60.0)
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--alpha", type=float, default=0.1)
    ap.add_argument("--random", type=int, default=0, metavar="N", help="N random instances per family")
    ap.add_argument("--price", type=float, default=None, help="random instances: one price for every agent")
    ap.add_argument("--dx", type=int, default=None, help="random instances: the state's dimension")
    ap.add_argument("--set", default="random", choices=sorted(FAMILY_SETS), help="which families --random runs")
    ap.add_argument("--settings", default="{}", metavar="JSON",
                    help="random instances: Settings fields, e.g. '{\"stall_grow\": 0}'")
    ap.add_argument("--family", default=None, help=argparse.SUPPRESS)    # one family, in this process
    a = ap.parse_args()
    try:
        settings = Settings(**json.loads(a.settings))
    except (ValueError, TypeError) as e:
        ap.error(f"--settings: {e} (a JSON object of Settings fields: {', '.join(Settings._fields)})")
    if a.family:
        random_family(a.family, a.random, a.seed, a.time_limit, a.price, a.dx, settings)
        return
    if a.random:
        for name in FAMILY_SETS[a.set]:
            if a.only and name not in a.only:
                continue
            extra = (["--price", str(a.price)] if a.price is not None else []) + \
                (["--dx", str(a.dx)] if a.dx is not None else []) + ["--settings", a.settings]
            subprocess.run([sys.executable, __file__, "--random", str(a.random), "--family", name,
                            "--seed", str(a.seed), "--time-limit", str(a.time_limit)] + extra, check=True)
        return
    for name, kw in FAMILIES.items():
        if a.only and name not in a.only:
            continue
        t0 = time.perf_counter()
        p = random_instance(a.seed, alpha=a.alpha, **kw)
        info = jcco_jax.compile_structure(p)
        r, st = bounded_search(p, info=info, time_limit=a.time_limit, progress=False)
        gap = relative_gap(r.lower_bound, r.best_total)
        print(f"{name:16s} k={info.n_options:5d} m={jcco_jax.core.team.max_slots(info):3d} "
              f"J={r.best_total:.6f} lower={r.lower_bound:.6f} gap={gap:.2e} proven={r.proven_optimal} "
              f"search {r.seconds:.1f} s (wall {time.perf_counter() - t0:.1f} s) nodes={st.nodes} "
              f"stage values={st.stage_evaluations} perspective={st.perspective_bounds} dual tree={st.dual_tree_nodes} "
              f"comps={st.closed_components}/"
              f"{st.components} stopped={st.stopped} peak {peak_rss_mib():.0f} MiB", flush=True)


if __name__ == "__main__":
    main()
