"""The perspective bound of one-stage searches in three forms side by side (docs/bounded.md,
"The perspective bound in the one-stage searches").

    python bench/bench_stage_perspective.py [--family sc-n60-d6-H12] [--seed 101] [--nodes 16]

For the own-time relaxation's stage searches of a ``--set scale`` family
(``random_family_instance`` of bench_bounded.py: every older slot shared, the stage's own-time
observations free at their prices), ``--nodes`` random nodes per stage (each own-time
observation shared, free or never shared), one problem's bounds computed by the dense
kernel (a) with every control row and Z_h whole, (b) with the control rows that act only,
(c) on the stage oracle's reduced problem as well (what the search runs): per form the time
per bound (batches of the oracle's CPU size, after one warm-up batch per form), the ratio
against (a), and the bounds' least and largest difference against (a), relative to the
stage's value with nothing free shared (positive: the form's bound is higher).  Run by hand;
never by CI.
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
from bench_bounded import SCALE_FAMILIES, random_family_instance  # noqa: E402
from jcco_jax.core.team import max_slots  # noqa: E402
from jcco_jax.search import perspective as P  # noqa: E402
from jcco_jax.search.bounded.setup import setup  # noqa: E402


def _keys(s, rng, count):
    """Per stage: (base, var) of its relaxation search and ``count`` random node keys."""
    out = {}
    for h in range(len(s.full_h)):
        own = [(v.bits[0], v.price) for v in s.variables if v.stages[0] == h]
        var = sum(1 << b for b, _ in own)
        base = s.full_h[h] & ~var
        keys = []
        for _ in range(count):
            lab = rng.choice(3, size=len(own), p=[0.8, 0.1, 0.1])      # free, shared, never shared
            I = base | sum(1 << b for (b, _), x in zip(own, lab) if x == 1)
            F = sum(1 << b for (b, _), x in zip(own, lab) if x == 0)
            keys.append((h, I, F, tuple((b, p) for (b, p), x in zip(own, lab) if x == 0)))
        out[h] = (base, var, keys)
    return out


def _timed(oracle, keys):
    """Seconds per bound over ``keys`` (one warm-up batch first, not timed) and the bounds."""
    oracle.ensure(keys[:4])
    t0 = time.perf_counter()
    oracle.ensure(keys[4:])
    return (time.perf_counter() - t0) / max(1, len(keys) - 4), np.array([oracle.get(k) for k in keys])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--family", default="sc-n60-d6-H12", choices=sorted(SCALE_FAMILIES))
    ap.add_argument("--seed", type=int, default=101)
    ap.add_argument("--nodes", type=int, default=16)
    a = ap.parse_args()
    p = random_family_instance(a.seed, **SCALE_FAMILIES[a.family])
    info = jcco_jax.compile_structure(p)
    s = setup(p, info)
    m = max_slots(info)
    nodes = _keys(s, np.random.default_rng(a.seed), a.nodes)
    keys = [k for _, _, ks in nodes.values() for k in ks]
    real = P._acting_controls
    P._acting_controls = lambda Lam, K, fr, fon: (Lam, K, fr)
    whole = P.PerspectiveOracle(P.perspective_data(s.data), m)
    P._acting_controls = real
    acting = P.PerspectiveOracle(P.perspective_data(s.data), m)
    recs = [(h, s.oracle.reduced_record(h, base, var)) for h, (base, var, _) in nodes.items()]
    reduced = P.PerspectiveOracle(P.perspective_data(s.data), m).restricted(recs)   # its own memo
    sizes = sorted({v.data.Sigma.shape[-1] for v in getattr(reduced, "views", {0: reduced}).values()})
    print(f"{p.name}: {len(keys)} nodes, Z_h of {s.data.Sigma.shape[-1]} components, "
          f"{s.data.Lam.shape[-1]} control rows ({acting.data.Lam.shape[-1]} act), "
          f"reduced sizes {sizes}" + ("" if sizes[-1] < s.data.Sigma.shape[-1] else " (none smaller: (c) is (b))"))
    timed = {name: _timed(o, keys) for name, o in (("(a) every row, Z_h whole", whole), ("(b) acting rows", acting),
                                                   ("(c) reduced problem", reduced))}
    # f(I) after the timings: one large batch of stage values left the kernels after it 2x
    # slower in this process (measured 2026-12-24; not understood)
    scale = s.oracle.values([(k[0], k[1]) for k in keys])
    t_a, b_a = timed["(a) every row, Z_h whole"]
    for name, (t, b) in timed.items():
        d = (b - b_a) / np.abs(scale)
        ok = np.isfinite(d)
        print(f"  {name:28s} {t * 1e3:8.2f} ms a bound  ratio {t_a / t:6.1f}  "
              f"bound - (a): [{np.min(d[ok]) if ok.any() else 0:+.1e}, {np.max(d[ok]) if ok.any() else 0:+.1e}] "
              f"of f(I)  finite {int(np.isfinite(b).sum())}/{len(b)}", flush=True)


if __name__ == "__main__":
    main()
