"""Scale of the exact frontier (docs/frontier.md): the whole frontier against one solve of the same problem.

    python bench/bench_frontier.py [--csv bench/results/frontier.csv] [--skip-large] [--skip-grid]

* one-step delay n = 10, H = 50 (k = 500) and turn-based n = 5, H = 50: one ``solve``
  (policy=False: the schedule search; the policy is not part of the frontier either) and
  one ``frontier`` (Pareto points for every element count + every breakpoint of J*(lambda)),
  each timed first (compilation included) and warm (second call), with the ratio and the
  process's peak memory and the DP's own table estimate (the whole horizon as one DP in its
  runs of budget levels; where the times split into components, as under one-step delay, the
  components' tables are smaller);
* the paper's experiment grid (4 structures x 10 seeds, Section VI-B sizes): every instance's
  frontier, with the stage tables vmapped over the seeds and the budgeted DP vmapped over
  them (``frontier_batch``), total wall time; and the same grid by ``frontier`` one instance
  at a time (envelope included);
* thousands of steps: one-step delay n = 4, H = 2000 (8001 Pareto points), frontier against one
  solve.
Run by hand; never by CI.
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jcco_jax  # noqa: E402
from jcco_jax._numerics import as_jax  # noqa: E402
from jcco_jax.core.budget import addable_slots, budget_dp_bytes, budget_segments  # noqa: E402
from jcco_jax.core.lqr import centralized_riccati  # noqa: E402
from jcco_jax.core.team import decomposition_tables, max_slots, stage_index, stage_value_tables  # noqa: E402
from jcco_jax.experiment import PAPER_HORIZON, random_instance, random_params  # noqa: E402
from jcco_jax.prepared import prepare  # noqa: E402
from jcco_jax.search.frontier import frontier_batch, stage_tables as _tables  # noqa: E402
from common import PAPER, peak_rss_mib, timed, write_csv  # noqa: E402

LARGE = [("one_step_delay", dict(n=10, H=50)), ("turn_based", dict(n=5, H=50))]


def large(rows):
    print(f"{'instance':<28}{'k':>5}{'m':>4}{'E':>5}{'solve 1st':>10}{'solve warm':>11}{'front 1st':>10}"
          f"{'front warm':>11}{'ratio warm':>11}{'ratio 1st':>10}{'points':>7}{'pieces':>7}{'DP MiB':>8}{'RSS MiB':>9}"
          f"{'jcco solve s':>13}{'jcco frontier s':>16}{'ratio':>6}")
    for structure, kw in LARGE:
        p = random_instance(0, structure, **kw)
        info = jcco_jax.compile_structure(p)
        m = max_slots(info)
        s1, ts1 = timed(lambda: jcco_jax.solve(p, policy=False, method="decomposition"))
        s2, ts2 = timed(lambda: jcco_jax.solve(p, policy=False, method="decomposition"))
        f1, tf1 = timed(lambda: jcco_jax.frontier(p, method="decomposition"))
        f2, tf2 = timed(lambda: jcco_jax.frontier(p, method="decomposition"))
        # the envelope at lambda = 1 is the solve's optimum
        q = [q for q in f2.envelope if q.lambda_from <= 1.0 <= q.lambda_to][0]
        assert abs(q.control_cost + q.communication_cost - s2.total_cost) <= 1e-9 * s2.total_cost
        cli_s, cli_f = cli_times(p)
        E = f2.max_elements
        T = _tables(prepare(p, check=False, info=info), True)          # the code table of the whole horizon as one DP, in its runs
        seg = budget_segments(addable_slots(T.tab, T.weight).weight, E)
        dp = budget_dp_bytes(info.horizon, m, E, 1, info.agents, seg) / 2 ** 20
        name = f"{structure} " + " ".join(f"{k}={v}" for k, v in kw.items())
        print(f"{name:<28}{info.n_options:>5}{m:>4}{E:>5}{ts1:>10.2f}{ts2:>11.2f}{tf1:>10.2f}{tf2:>11.2f}"
              f"{tf2 / ts2:>11.1f}{tf1 / ts1:>10.1f}{len(f2.points):>7}{len(f2.envelope):>7}{dp:>8.0f}"
              f"{peak_rss_mib():>9.0f}{cli_s:>13.1f}{cli_f:>16.1f}{cli_f / cli_s:>6.1f}")
        rows.append(dict(case=name, k=info.n_options, m=m, E=E, solve_first_s=f"{ts1:.3f}", solve_warm_s=f"{ts2:.3f}",
                         frontier_first_s=f"{tf1:.3f}", frontier_warm_s=f"{tf2:.3f}", points=len(f2.points),
                         pieces=len(f2.envelope), evaluations=f2.evaluations, dp_mib=f"{dp:.0f}",
                         peak_rss_mib=f"{peak_rss_mib():.0f}", cli_solve_s=f"{cli_s:.2f}",
                         cli_frontier_s=f"{cli_f:.2f}"))


def cli_times(p):
    """Wall seconds of ``jcco solve FILE --json --no-policy`` and ``jcco frontier FILE --json``,
    each a fresh process without the persistent compilation cache (compilation included)."""
    import json
    import os
    import subprocess
    import sys
    import tempfile
    from jcco_jax.problem import problem_to_dict
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "p.json")
        with open(path, "w") as f:
            json.dump(problem_to_dict(p), f)
        env = dict(os.environ, JCCO_NO_CACHE="1")
        out = []
        for cmd in (["solve", path, "--json", "--no-policy", "--method", "decomposition"],
                    ["frontier", path, "--json", "--method", "decomposition"]):
            t = time.perf_counter()
            subprocess.run([sys.executable, "-m", "jcco_jax"] + cmd, env=env, check=True, stdout=subprocess.DEVNULL)
            out.append(time.perf_counter() - t)
    return out[0], out[1]


def grid(rows, seeds=range(1, 11)):
    t0 = time.perf_counter()
    n_points = 0
    for structure, kw in PAPER:
        H = PAPER_HORIZON[structure]
        keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
        batch = jax.vmap(lambda k: random_params(k, structure, 3, H))(keys)
        first = random_instance(seeds[0], structure)
        info = jcco_jax.compile_structure(first)
        tab = decomposition_tables(info, first.alpha)
        _, Lam, K = jax.vmap(centralized_riccati)(batch)
        const, f = jax.jit(jax.vmap(stage_value_tables, in_axes=(0, None, None)))(batch, as_jax(info.layout),
                                                                                  stage_index(info, tab, Lam, K))
        out = frontier_batch(info, np.asarray(const), np.asarray(f))
        n_points += sum(len(b.elements) for b in out)
    t_batch = time.perf_counter() - t0
    t0 = time.perf_counter()
    pieces = 0
    for structure, kw in PAPER:
        for s in seeds:
            fr = jcco_jax.frontier(random_instance(s, structure, **{k: v for k, v in kw.items() if k != "n"}))
            pieces += len(fr.envelope)
    t_each = time.perf_counter() - t0
    print(f"paper grid (4 structures x {len(seeds)} seeds): frontier_batch {t_batch:.1f} s ({n_points} points); "
          f"frontier() one by one with envelopes {t_each:.1f} s ({pieces} pieces)")
    rows.append(dict(case="paper grid 4x10", k="", m="", E="", solve_first_s="", solve_warm_s="",
                     frontier_first_s=f"{t_batch:.3f}", frontier_warm_s=f"{t_each:.3f}", points=n_points,
                     pieces=pieces, evaluations="", dp_mib="", peak_rss_mib=f"{peak_rss_mib():.0f}"))


def long_horizon(rows, H=2000):
    """Thousands of steps: one-step delay n = 4, H = 2000 (k = 8000, 8001 Pareto points, 2000
    components of one time each): one solve and the frontier, both warm, through the API."""
    p = random_instance(0, "one_step_delay", n=4, H=H)
    jcco_jax.solve(p, policy=False)
    s, ts = timed(lambda: jcco_jax.solve(p, policy=False))
    f1, tf1 = timed(lambda: jcco_jax.frontier(p))
    f, tf = timed(lambda: jcco_jax.frontier(p))
    print(f"one_step_delay n=4 H={H}: solve warm {ts:.2f} s, frontier first {tf1:.1f} s, warm {tf:.1f} s "
          f"({tf / ts:.1f}x), {len(f.points)} points, {len(f.envelope)} pieces, peak RSS {peak_rss_mib():.0f} MiB")
    rows.append(dict(case=f"one_step_delay n=4 H={H}", k=4 * H, m="", E=f.max_elements, solve_first_s="",
                     solve_warm_s=f"{ts:.3f}", frontier_first_s=f"{tf1:.3f}", frontier_warm_s=f"{tf:.3f}",
                     points=len(f.points), pieces=len(f.envelope), evaluations=f.evaluations, dp_mib="",
                     peak_rss_mib=f"{peak_rss_mib():.0f}"))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--csv", default="bench/results/frontier.csv")
    ap.add_argument("--skip-large", action="store_true")
    ap.add_argument("--skip-grid", action="store_true")
    ap.add_argument("--skip-long", action="store_true", help="skip one-step delay n = 4, H = 2000")
    a = ap.parse_args()
    rows = []
    if not a.skip_large:
        large(rows)
    if not a.skip_grid:
        grid(rows)
    if not a.skip_long:
        long_horizon(rows)
    if rows:
        write_csv(a.csv, rows)


if __name__ == "__main__":
    main()
