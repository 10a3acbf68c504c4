"""A person's wait: fresh ``jcco`` processes, first run (empty compilation cache) and warm.

    python bench/bench_latency.py [--repeat 2] [--skip-large]

Prints, per command, the wall and user CPU seconds of a first run with an empty persistent
cache and of the warm runs after it (the cache filled), next to the floor (a Python process
that imports JAX and runs one operation), and the size of the ``--json`` answers.  The
problems: the paper example, the 4-car platoon (examples/platoon.py: d_x = 8, H = 30, 120
sharing options) and the 20-car platoon with ``--time-limit 20`` (k = 600, d_x = 40).
Each command runs in its own process with its own cache folder (XDG_CACHE_HOME).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import resource
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
FLOOR = ("import jax; jax.config.update('jax_enable_x64', True); import jax.numpy as jnp; "
         "float(jnp.ones(3).sum())")


def timed(cmd, env, out=None):
    """(wall s, user+sys CPU s of the child, stdout bytes) of one process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, check=False)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, cmd))}: exit {r.returncode}: {r.stderr.decode()[-500:]}")
    if out is not None:
        pathlib.Path(out).write_bytes(r.stdout)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), len(r.stdout)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=2, help="warm runs after the first")
    ap.add_argument("--skip-large", action="store_true", help="leave out the 20-car platoon")
    a = ap.parse_args()
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="jcco_latency_"))
    py = sys.executable
    for cars in (4, 20):
        subprocess.run([py, str(ROOT / "examples" / "platoon.py"), "--cars", str(cars), "--out",
                        str(tmp / f"platoon{cars}.json")], check=True, stdout=subprocess.DEVNULL)
    jcco = [py, "-m", "jcco_jax"]
    cases = [("floor (import jax, one operation)", [py, "-c", FLOOR]),
             ("jcco solve paper_example.json", jcco + ["solve", str(ROOT / "examples" / "paper_example.json")]),
             ("jcco solve platoon4.json", jcco + ["solve", str(tmp / "platoon4.json")]),
             ("jcco solve platoon4.json --json", jcco + ["solve", str(tmp / "platoon4.json"), "--json"])]
    if not a.skip_large:
        cases.append(("jcco solve platoon20.json --time-limit 20",
                      jcco + ["solve", str(tmp / "platoon20.json"), "--time-limit", "20"]))
    print(f"{'command':45s} {'first wall':>10s} {'cpu':>7s} {'warm wall':>10s} {'cpu':>7s} {'stdout':>10s}")
    for name, cmd in cases:
        env = dict(os.environ, XDG_CACHE_HOME=str(tmp / ("cache_" + str(abs(hash(name))))))
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        env.pop("JCCO_NO_CACHE", None)
        first = timed(cmd, env)
        warm = [timed(cmd, env) for _ in range(a.repeat)]
        best = min(warm, key=lambda w: w[0]) if warm else first
        print(f"{name:45s} {first[0]:9.2f}s {first[1]:6.2f}s {best[0]:9.2f}s {best[1]:6.2f}s {best[2]:9,d}B",
              flush=True)
    print(f"(date {time.strftime('%Y-%m-%d')}, {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.1f}; warm: the best of {a.repeat})")


if __name__ == "__main__":
    main()
