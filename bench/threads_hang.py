"""XLA's CPU runtime and two threads: which programs hang when two threads run them at once.

Why the library's top-level calls run one at a time on the CPU (jcco_jax/programs.py,
docs/performance.md "Several threads").  Each pattern runs ``--repeat`` times, each in a
child process: a jitted, vmapped program over a batch of 4 (128 x 128) is called 50 times
by each of two threads; a child that has not finished within ``--timeout`` seconds has hung
(every thread waiting, 0 % CPU).  It is a race: the counts are what a run saw.  Then the
library itself: two threads each running ``bounded_search`` on a single controller n = 60,
delay 6, H = 12 instance (20 s limit each).  With the library's lock they run one after the
other (about 40 s); that run only shows the lock by its time (without the lock such short
searches finished in about 23 s in four runs; two 40 s searches hung).

    python bench/threads_hang.py [--timeout 60] [--repeat 3] [--skip-search]
"""

from __future__ import annotations

import argparse
import pathlib
import subprocess
import sys
import time

PATTERNS = {
    "eigh": "jnp.linalg.eigh(x)[0][0]",
    "eigh in a fori_loop": "jax.lax.fori_loop(0, 3, lambda i, c: c + jnp.linalg.eigh(x + c)[0][0], 0.0)",
    "cholesky in a while_loop": "jax.lax.while_loop(lambda c: c[1] < 3, lambda c: (c[0] + jnp.linalg.cholesky("
                                "x + (c[0] + 300.0) * jnp.eye(128))[0, 0], c[1] + 1), (0.0, 0))[0]",
    "eigh in a while_loop": "jax.lax.while_loop(lambda c: c[1] < 3, lambda c: (c[0] + jnp.linalg.eigh(x + c[0])[0][0], "
                            "c[1] + 1), (0.0, 0))[0]",
    "solve in a while_loop": "jax.lax.while_loop(lambda c: c[1] < 3, lambda c: (c[0] + jnp.linalg.solve("
                             "x + 300.0 * jnp.eye(128), x[0])[0], c[1] + 1), (0.0, 0))[0]",
}

CHILD = """
import threading, jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
f = jax.jit(jax.vmap(lambda x: {body}))
a = np.random.default_rng(0).random((4, 128, 128)); a = a + np.swapaxes(a, 1, 2)
np.asarray(f(a))
def go():
    for _ in range(50):
        np.asarray(f(a))
ts = [threading.Thread(target=go) for _ in range(2)]
[t.start() for t in ts]; [t.join() for t in ts]
"""

SEARCH = """
import sys, threading
sys.path.insert(0, {bench!r})
from bench_bounded import random_family_instance, SCALE_FAMILIES
from jcco_jax.search.bounded import bounded_search
ps = [random_family_instance(s, **SCALE_FAMILIES["sc-n60-d6-H12"]) for s in (11, 12)]
ts = [threading.Thread(target=lambda p=p: bounded_search(p, time_limit=20, progress=False)) for p in ps]
[t.start() for t in ts]; [t.join() for t in ts]
"""


def _run(code: str, timeout: float) -> str:
    t0 = time.perf_counter()
    try:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "hung"
    dt = time.perf_counter() - t0
    return f"{dt:.1f} s" if out.returncode == 0 else f"error {out.returncode}: {out.stderr.strip()[-200:]}"


def _runs(code: str, timeout: float, repeat: int) -> str:
    got = [_run(code, timeout) for _ in range(repeat)]
    return f"hung {got.count('hung')} of {repeat} (no answer in {timeout:.0f} s); ran: {', '.join(g for g in got if g != 'hung') or '-'}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds after which a child counts as hung")
    ap.add_argument("--repeat", type=int, default=3, help="child processes per pattern")
    ap.add_argument("--skip-search", action="store_true", help="only the few-line programs")
    args = ap.parse_args()
    import jax
    print(f"jax {jax.__version__}; two threads, 50 calls each, batch of 4 (128 x 128)", flush=True)
    for name, body in PATTERNS.items():
        print(f"  {name:26s} {_runs(CHILD.format(body=body), args.timeout, args.repeat)}", flush=True)
    if not args.skip_search:
        bench = str(pathlib.Path(__file__).resolve().parent)
        print(f"  two bounded_search threads {_runs(SEARCH.format(bench=bench), 3 * args.timeout, 1)}", flush=True)


if __name__ == "__main__":
    main()
