"""The certificate audit at scale (docs/certificates.md): every "proven" and "exact" the solver prints is true.

    python bench/audit_certificates.py [--instances 10000] [--seed 0] [--shapes a,b] [--kinds a,b]
                                       [--engines a,b] [--units 0.3] [--xla-defaults] [--show 20]

Draws random small problems from the audit's fixed menu of shapes (tests/audit.py: every
baseline structure, vector observations, a release table; few shapes, so that the library
compiles few programs) and kinds (per-agent prices near the value of sharing, one price,
free agents, all prices 0, tiny and huge prices, exact ties, a price at a breakpoint,
near-singular noise), runs a random handful of engines and stop rules on each (solve with
every method, bounded_search stopped by time and gap, frontier with every method, budgets
of 0 and of every element count, per-step budgets, closed loop), and checks every answer
against the NumPy reference's brute force over every schedule (tests/reference.py): lower
bound <= truth <= printed cost, proven => the truth, exact => the brute-force frontier and
envelope.  A fraction ``--units`` of the problems is also solved with every cost times s
(s from 1e-13 to 1e13): same schedule, same proof status, bounds times s.

An instance is one engine call on one problem.  Prints, at the end, how many instances of
each kind and engine it ran and the largest value of each property (<= 0: holds; > 0 is a
violation, relative to |truth|), and every violation found (the first ``--show``).  Exit
status 1 if any.  Compiles as the test suite does (tests/compile_settings.py: XLA's
optimisation passes off, faster to compile, the same math) unless ``--xla-defaults``.
Run by hand; never by CI (the CI slice is tests/test_certificates.py).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import threading
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--instances", type=int, default=10_000, help="engine calls to run (default 10000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--shapes", default=None, help="comma-separated shape names (default: every one)")
    ap.add_argument("--kinds", default=None, help="comma-separated kinds (default: every one)")
    ap.add_argument("--engines", default=None, help="comma-separated engines (default: every one but relax)")
    ap.add_argument("--per-problem", type=int, default=5, help="engines run on each problem (default 5)")
    ap.add_argument("--units", type=float, default=0.3, help="fraction of problems also run in other units")
    ap.add_argument("--xla-defaults", action="store_true", help="compile with XLA's default settings")
    ap.add_argument("--show", type=int, default=20, help="violations printed in full")
    args = ap.parse_args(argv)

    from tqdm import tqdm
    bar = tqdm(total=args.instances, desc="certificate audit", unit="inst", dynamic_ncols=True, mininterval=0.2)
    bar.set_postfix_str("importing and compiling")
    stop = threading.Event()

    def tick():                        # the bar moves (elapsed time) while a first call compiles
        while not stop.wait(0.5):
            bar.refresh()
    threading.Thread(target=tick, daemon=True).start()

    if not args.xla_defaults:
        import compile_settings
        compile_settings.apply()
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import audit as A

    shapes = args.shapes.split(",") if args.shapes else list(A.SHAPES)
    kinds = args.kinds.split(",") if args.kinds else list(A.KINDS)
    engines = args.engines.split(",") if args.engines else list(A.ENGINES)
    menus = (("shape", shapes, A.SHAPES), ("kind", kinds, A.KINDS), ("engine", engines, A.ENGINES + A.EXTRA_ENGINES))
    for name, menu, known in menus:
        bad = [x for x in menu if x not in known]
        if bad:
            ap.error(f"unknown {name}: {', '.join(bad)} (known: {', '.join(known)})")
    rng = np.random.default_rng(args.seed)
    au = A.Audit()
    problems, t0 = 0, time.perf_counter()
    done = [0]

    def moved():
        n = sum(au.instances.values())
        bar.update(n - done[0])
        done[0] = n
        bar.set_postfix_str(f"problems {problems}, violations {len(au.violations)}, errors {len(au.errors)}")

    try:
        while done[0] < args.instances:
            shape = shapes[int(rng.integers(len(shapes)))]
            kind = kinds[int(rng.integers(len(kinds)))]
            seed = args.seed * 1_000_003 + problems
            pick = [engines[j] for j in rng.choice(len(engines), min(args.per_problem, len(engines)), replace=False)]
            scales = (1.0,)
            if rng.random() < args.units:
                others = [s for s in A.SCALES if s != 1.0]
                scales = (1.0, others[int(rng.integers(len(others)))])
            problems += 1
            bar.set_postfix_str(f"problems {problems}: {shape} {kind}")
            try:
                A.audit_case(au, shape, kind, seed, pick, scales, on_instance=moved)
            except Exception as exc:          # a problem the generator could not build: reported
                au.errors.append(f"kind={kind} shape={shape} seed={seed}: building the case: "
                                 f"{type(exc).__name__}: {exc}")
            moved()
    except KeyboardInterrupt:
        print("\ninterrupted: the summary of what ran", file=sys.stderr)
    finally:
        stop.set()
        bar.close()
    print(report(au, problems, time.perf_counter() - t0, args.show))
    return 1 if au.violations or au.errors else 0


def report(au, problems: int, seconds: float, show: int) -> str:
    kinds = sorted({k for k, _ in au.instances})
    engines = sorted({e for _, e in au.instances})
    total = sum(au.instances.values())
    w = max([len(e) for e in engines] + [6])
    lines = [f"{total} instances on {problems} problems in {seconds:.0f} s; "
             f"{len(au.violations)} violations, {len(au.errors)} engine errors, "
             f"{sum(au.refusals.values())} numerical-failure refusals", "",
             "instances per engine (rows) and kind (columns):",
             " " * (w + 2) + "".join(f"{k[:10]:>11}" for k in kinds) + f"{'all':>8}"]
    for e in engines:
        row = [au.instances.get((k, e), 0) for k in kinds]
        lines.append(f"  {e:<{w}}" + "".join(f"{x:>11}" for x in row) + f"{sum(row):>8}")
    col = [sum(au.instances.get((k, e), 0) for e in engines) for k in kinds]
    lines.append(f"  {'all':<{w}}" + "".join(f"{x:>11}" for x in col) + f"{sum(col):>8}")
    shapes = sorted({s for s, _ in au.shapes})
    lines += ["", "instances per shape: " + ", ".join(
        f"{s} {sum(v for (s2, _), v in au.shapes.items() if s2 == s)}" for s in shapes)]
    lines += ["", "largest violation of each property (relative to |truth|, beyond its tolerance: 0 expected;",
              "margin: the closest any check came to its tolerance, <= 0):"]
    for prop in sorted(au.worst_prop):
        v, where = au.worst_prop[prop]
        checks = sum(n for (_, _, p), n in au.checks.items() if p == prop)
        lines.append(f"  {prop:<28} violation {max(v, 0.0):>9.3e}  margin {min(v, 0.0):>10.3e}  ({checks} checks)"
                     + (f"  worst: kind={where.kind} shape={where.shape} seed={where.seed} scale={where.scale:g} "
                        f"engine={where.engine}" if where is not None and v > 0 else ""))
    bad = sorted({(e, p) for (_, e, p), v in au.worst.items() if v > 0})
    if bad:
        lines += ["", "violated (engine, property): largest violation, violations per kind"]
        for e, p in bad:
            worst = max(v for (_, e2, p2), v in au.worst.items() if (e2, p2) == (e, p))
            per = {}
            for v in au.violations:
                if (v.engine, v.prop) == (e, p):
                    per[v.kind] = per.get(v.kind, 0) + 1
            lines.append(f"  {e:<{w}}  {p:<28} {worst:.3e}  " + ", ".join(f"{k} {n}" for k, n in sorted(per.items())))
    if au.violations:
        lines += ["", f"violations (first {min(show, len(au.violations))} of {len(au.violations)}):"]
        lines += ["  " + str(v) for v in au.violations[:show]]
    if au.refusals:
        lines += ["", "one-line 'numerical failure' refusals (no number printed), per (kind, engine): "
                  + ", ".join(f"{k}/{e} {n}" for (k, e), n in sorted(au.refusals.items()))]
    if au.errors:
        lines += ["", f"engine errors (first {min(show, len(au.errors))} of {len(au.errors)}):"]
        lines += ["  " + e for e in au.errors[:show]]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
