"""Exhaustive Theorem 4 schedule costing: JAX (vmapped, chunked) against plain NumPy and Ho-Chu.

    python bench/bench_exhaustive.py [--structure one_step_delay] [--agents 3] [--horizon 7]
                                     [--numpy-samples 2000] [--full] [--csv bench/results/exhaustive.csv]

Prints a table (throughput in schedules per second, and the ratios) and writes a CSV.
Baselines, in the same run: a plain NumPy per-schedule implementation of the same
computation (bench/numpy_baseline.py) and the Ho-Chu convex reformulation, one QP per
schedule (tests/reference.py).
``--full`` also times the whole exhaustive search (2,097,152 schedules at the paper size).
Run by hand; never by CI.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import sys
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))

import jcco_jax  # noqa: E402
from jcco_jax._numerics import as_jax  # noqa: E402
from jcco_jax.schedule import batched_control_cost  # noqa: E402
from common import write_csv  # noqa: E402
from numpy_baseline import control_cost_np, stage_arrays_np  # noqa: E402
from problems import random_problem  # noqa: E402
from reference import ho_chu, shares_of  # noqa: E402


def stage_rate(p, info, params, layout, bits):
    """Stage evaluations per second of one vmapped :func:`jcco_jax.search.exhaustive._cost_step` (the
    first stage run per schedule by the shared-prefix search, from real filter states), and
    how many stages that search runs per schedule."""
    import jax.numpy as jnp
    from jcco_jax._numerics import RTOL
    from jcco_jax.core.digits import radix_tables
    from jcco_jax.core.filter import cib_filter, stage_arrays
    from jcco_jax.search.exhaustive import _cost_step, _prefix_plan, _stage_xs
    from jcco_jax.structure import schedule_mask

    plan = _prefix_plan(info, radix_tables(info))
    h = info.horizon - 1 if plan is None else plan[0] + 1
    xs = _stage_xs(params, layout)
    n_m = layout.may_measure.shape[-1]
    stages = stage_arrays(params, layout)
    bits = jnp.asarray(bits)
    masks = jax.vmap(lambda b: schedule_mask(layout, b)[h])(bits)
    Sig = jax.vmap(lambda b: cib_filter(stages, layout, schedule_mask(layout, b)).Sigma[h])(bits)
    x = jax.tree.map(lambda a: a[h], xs)
    f = jax.jit(jax.vmap(lambda S, m: _cost_step(S, (x, m), n_m, RTOL)))
    f(Sig, masks)[1].block_until_ready()
    reps, t = 0, time.perf_counter()
    while time.perf_counter() - t < 2.0:
        f(Sig, masks)[1].block_until_ready()
        reps += 1
    return bits.shape[0] * reps / (time.perf_counter() - t), info.horizon + 1 - h


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--structure", default="one_step_delay")
    ap.add_argument("--agents", type=int, default=3)
    ap.add_argument("--horizon", type=int, default=7)
    ap.add_argument("--numpy-samples", type=int, default=2000)
    ap.add_argument("--qp-samples", type=int, default=100)
    ap.add_argument("--jax-batch", type=int, default=4096)
    ap.add_argument("--host-devices", action="store_true",
                    help="one XLA host device per core (jcco_jax.sharding.host_cores_as_devices)")
    ap.add_argument("--full", action="store_true")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--csv", default="bench/results/exhaustive.csv")
    a = ap.parse_args()
    if a.host_devices:
        from jcco_jax.sharding import host_cores_as_devices
        host_cores_as_devices()                 # before the first JAX computation

    p = random_problem(np.random.default_rng(a.seed), a.structure, n=a.agents, H=a.horizon)
    info = jcco_jax.compile_structure(p)
    N = info.n_schedules
    print(f"{a.structure}, n={a.agents}, H={a.horizon}: k={info.n_options} options, {N:,} schedules; "
          f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__} "
          f"on {jax.devices()[0].platform} x {jax.local_device_count()}")
    rng = np.random.default_rng(0)

    # NumPy: one schedule at a time
    m = min(a.numpy_samples, N)
    idx = rng.choice(N, m, replace=False)
    bits = np.asarray(jcco_jax.schedule.index_to_bits(info, idx))
    stages = stage_arrays_np(p, info)
    t = time.perf_counter()
    ref = np.array([control_cost_np(p, info, stages, b) for b in bits])
    t_np = time.perf_counter() - t
    thr_np = m / t_np

    # Ho-Chu: one convex QP in the gains per schedule
    mq = min(a.qp_samples, m)
    t = time.perf_counter()
    ref_qp = np.array([ho_chu(p, shares_of(info, b.astype(int)))[0] for b in bits[:mq]])
    t_qp = time.perf_counter() - t
    thr_qp = mq / t_qp
    err_qp = float(np.max(np.abs(ref_qp - ref[:mq]) / np.abs(ref[:mq])))

    # JAX: the vmapped Theorem 4 path, compiled once
    params, layout = as_jax(p.params), as_jax(info.layout)
    B = min(a.jax_batch, N)
    bj = np.asarray(jcco_jax.schedule.index_to_bits(info, rng.choice(N, B, replace=B > N)))
    t = time.perf_counter()
    batched_control_cost(params, layout, bj).block_until_ready()
    t_compile = time.perf_counter() - t
    reps, t = 0, time.perf_counter()
    while time.perf_counter() - t < 3.0:
        batched_control_cost(params, layout, bj).block_until_ready()
        reps += 1
    t_jax = (time.perf_counter() - t) / reps
    thr_jax = B / t_jax
    check = np.asarray(batched_control_cost(params, layout, bits))
    err = float(np.max(np.abs(check - ref) / np.abs(ref)))

    # one Theorem 4 stage (filter step + stage term) vmapped over the same batch: the rate that
    # bounds the shared-prefix search, which still runs the last stages of every schedule
    thr_stage, tail_stages = stage_rate(p, info, params, layout, bj)

    rows = [("ho-chu QP (per schedule)", thr_qp), ("numpy (per schedule)", thr_np), ("jax (vmapped)", thr_jax)]
    print(f"\n{'implementation':<26}{'schedules/s':>14}{'jax / this':>12}")
    for name, thr in rows:
        print(f"{name:<26}{thr:>14,.1f}{thr_jax / thr:>12,.1f}")
    print(f"\none stage (filter step + stage term) vmapped: {thr_stage:,.0f} per s; the shared-prefix search runs "
          f"{tail_stages} stage(s) per schedule, so it cannot pass {thr_stage / tail_stages:,.0f} schedules/s "
          f"({thr_stage / tail_stages / thr_qp:,.0f}x Ho-Chu) here")
    print(f"\nagreement on {m} schedules: jax vs numpy max relative difference {err:.2e}; numpy vs Ho-Chu on {mq}: "
          f"{err_qp:.2e}; jax compile + first batch {t_compile:.2f} s")
    t_full = t_whole = None
    if a.full:   # the search as users run it (shared prefixes) and with the whole path per schedule
        for shared in (True, False):
            t = time.perf_counter()
            res = jcco_jax.exhaustive_search(p, progress=False, shared_prefixes=shared)
            dt = time.perf_counter() - t
            if shared:
                t_full, best = dt, res.best_total
            else:
                t_whole = dt
                assert res.best_total == best or abs(res.best_total - best) <= 1e-12 * abs(best)
            print(f"full exhaustive search of {N:,} schedules, {'shared prefixes' if shared else 'whole path per schedule'}"
                  f": {dt:.1f} s (compile included) = {N / dt:,.0f} schedules/s, {N / dt / thr_qp:,.0f}x Ho-Chu, "
                  f"{N / dt / thr_np:,.0f}x numpy ({jax.local_device_count()} device(s); best total {res.best_total:.6f})")
        print(f"shared prefixes / whole path: {t_whole / t_full:.2f}x")
    write_csv(a.csv, [dict(structure=a.structure, agents=a.agents, horizon=a.horizon, schedules=N,
                           hochu_per_s=f"{thr_qp:.2f}", numpy_per_s=f"{thr_np:.1f}", jax_per_s=f"{thr_jax:.1f}",
                           jax_over_numpy=f"{thr_jax / thr_np:.1f}", jax_over_hochu=f"{thr_jax / thr_qp:.1f}",
                           max_rel_diff=f"{err:.3e}", compile_s=f"{t_compile:.2f}",
                           stage_per_s=f"{thr_stage:.1f}", tail_stages=tail_stages,
                           full_search_s="" if t_full is None else f"{t_full:.1f}",
                           full_search_whole_path_s="" if t_whole is None else f"{t_whole:.1f}",
                           device=jax.devices()[0].device_kind, devices=jax.local_device_count())])
    print(f"wrote {a.csv}")


if __name__ == "__main__":
    main()
