"""The perspective bound's dense and structured operators side by side (docs/bounded.md,
"The structured perspective oracle").

    python bench/bench_structured.py [--sizes 40 100 300 1000] [--horizon 2] [--seed 101] [--roots]

For one-step-delay instances of each size (``random_family_instance`` of bench_bounded.py),
prints per form: the time of one accelerated proximal-gradient iteration (one problem, the
CPU's batch size for the structured form; the mean of 100 after a warm-up), the time of a
batch of 4 bounds (at most ITERATIONS iterations each) on random nodes (``--roots``: the
stages' roots at the problem's own prices), and the ratio dense / structured of the latter; and
the largest relative difference of the 4 bounds (the two forms bound the same problem where
the noises are independent); and the same 4 bounds by the latent dual (the structured
relaxation from its dual side, the search's oracle on structured data), with the ratio and
the bounds' largest signed relative difference (positive: the latent bound is higher)
against the structured primal kernel.  The dense form is skipped past ``--dense-max`` agents.  Run by
hand; never by CI.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import jcco_jax  # noqa: E402
from bench_bounded import random_family_instance  # noqa: E402
from jcco_jax.core.team import max_slots  # noqa: E402
from jcco_jax.search import perspective as P  # noqa: E402
from jcco_jax.search.lowrank import lowrank_data  # noqa: E402
from jcco_jax.search.stage import stage_data  # noqa: E402


def iteration_ms(pd, m: int, reps: int = 100) -> float:
    """Milliseconds of one iteration (one problem: stage 0, every slot free, price 0.05),
    vmapped over a batch of one as the search runs it (unbatched, XLA's CPU backend ran the
    same structured iteration about 3x slower at n = 300: 0.87 against 0.31 ms)."""
    def one(pd, h, k):
        rx, _, _ = P._relaxation(pd, h, jnp.zeros(m), jnp.ones(m), jnp.full(m, 0.05), P.RTOL, False)
        z = jnp.zeros_like(rx.Kpad)
        st = P._Apg(y=z, My=z, z=z, Mz=z, tk=1.0, tau=1e-3)
        return jnp.sum(jax.lax.fori_loop(0, k, lambda _, a: P._apg_step(rx, a), st).y)

    def steps(pd, k):
        return jax.vmap(lambda h: one(pd, h, k))(jnp.zeros(1, jnp.int32))
    f = jax.jit(steps, static_argnums=1)
    for k in (1, reps + 1):
        f(pd, k).block_until_ready()
    t0 = time.perf_counter()
    f(pd, 1).block_until_ready()
    one = time.perf_counter() - t0
    t0 = time.perf_counter()
    f(pd, reps + 1).block_until_ready()
    return (time.perf_counter() - t0 - one) / reps * 1e3


def nodes(info, m: int, rng, alpha, roots: bool):
    """4 nodes (h, shared, free, price): random ones (slots free, shared or out at random,
    prices uniform in [0, 0.2]) or, with ``roots``, the stages' roots (every slot free at
    the problem's own prices: the search's first and hardest bounds)."""
    B = 4
    hs = np.arange(B) % info.horizon if roots else rng.integers(0, info.horizon, size=B)
    sh, fr, pr = np.zeros((B, m)), np.zeros((B, m)), np.zeros((B, m))
    for k in range(B):
        slots = info.slots[hs[k] + 1]
        ms = len(slots)
        lab = np.zeros(ms, int) if roots else rng.integers(0, 3, size=ms)
        lab[0] = 0
        sh[k, :ms], fr[k, :ms] = lab == 1, lab == 0
        pr[k, :ms] = [alpha[a - 1] for a, _ in slots] if roots else rng.uniform(0, 0.2, ms)
    return hs, sh, fr, pr


def bounds(pd, node_set) -> tuple:
    """(seconds, values) of 4 bounds (at most ITERATIONS iterations each) at ``node_set``
    (after a warm-up call)."""
    hs, sh, fr, pr = node_set
    B = len(hs)
    extra = (np.full(B, np.inf), np.full(B, -np.inf), np.zeros((B,) + pd.own.shape[1:]), np.zeros(B))
    args = [jnp.asarray(x) for x in (hs, sh, fr, pr) + extra]
    np.asarray(P._bounds_jit(pd, *args, P.ITERATIONS, per_node_nu=True)[0])
    t0 = time.perf_counter()
    vals = np.asarray(P._bounds_jit(pd, *args, P.ITERATIONS, per_node_nu=True)[0])
    return time.perf_counter() - t0, vals


def latent_bounds(pd, node_set) -> tuple:
    """(seconds, values) of the same 4 bounds by the latent dual (one node a call, as the
    CPU oracle runs it; after a warm-up call)."""
    from jcco_jax.search.latent import latent_bounds_jit
    hs, sh, fr, pr = node_set
    B = len(hs)
    du, r = pd.own.shape[1], pd.lowrank.F.shape[-1]

    def run():
        return [float(latent_bounds_jit(pd, *(jnp.asarray(x[k: k + 1]) for x in (hs, sh, fr, pr)), jnp.full(1, np.inf),
                                        jnp.zeros((1, du, r)),
                                        iterations=P.LATENT_ITERATIONS)[0][0]) for k in range(B)]
    run()
    t0 = time.perf_counter()
    vals = np.array(run())
    return time.perf_counter() - t0, vals


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[40, 100, 300, 1000])
    ap.add_argument("--horizon", type=int, default=2)
    ap.add_argument("--seed", type=int, default=101)
    ap.add_argument("--dense-max", type=int, default=300, help="largest size timed in dense form")
    ap.add_argument("--roots", action="store_true", help="the stages' roots at the problem's prices, not random nodes")
    args = ap.parse_args()
    print(f"{'n':>6} {'form':>10} {'iteration':>11} {'4 bounds':>10} {'ratio':>7} {'rel diff':>13}")
    for n in args.sizes:
        p = random_family_instance(args.seed, "one_step_delay", n, args.horizon)
        info = jcco_jax.compile_structure(p)
        _, data = stage_data(p, info)
        lr = lowrank_data(data.Sigma, data.Lam, data.fr, data.fc, data.fon, p.params.Q2, p.params.B, p.control_dims)
        m = max_slots(info)
        forms = [("structured", P.perspective_data(data, lr))] if lr is not None else []
        if n <= args.dense_max:
            forms.insert(0, ("dense", P.perspective_data(data)))
        rows = {}
        node_set = nodes(info, m, np.random.default_rng(args.seed), np.asarray(p.alpha), args.roots)
        for name, pd in forms:
            rows[name] = (iteration_ms(pd, m), *bounds(pd, node_set))
        if lr is not None:
            rows["latent"] = (float("nan"), *latent_bounds(forms[-1][1], node_set))
        for name, (it, sec, vals) in rows.items():
            ref = {"structured": "dense", "latent": "structured"}.get(name)
            ratio = rows[ref][1] / sec if ref in rows else float("nan")
            diff = float(np.max((vals - rows[ref][2]) / np.abs(rows[ref][2]))) if ref in rows else float("nan")
            print(f"{n:>6} {name:>10} {it:>9.3f} ms {sec:>8.3f} s {ratio:>7.1f} {diff:>13.1e}", flush=True)


if __name__ == "__main__":
    main()
