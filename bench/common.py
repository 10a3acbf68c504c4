"""Shared pieces of the bench scripts (run as ``python bench/NAME.py``, so this is importable)."""

from __future__ import annotations

import csv
import os
import time

#: the paper's Section VI experiment sizes, one instance family per structure
PAPER = [("one_step_delay", dict(n=3, H=7)), ("one_direction_one_step_delay", dict(n=3, H=7)),
         ("single_controller", dict(n=3, H=6, delay=2)), ("turn_based", dict(n=3, H=6))]


def timed(fn):
    """(fn(), wall seconds)."""
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def timed_cpu(fn):
    """(fn(), wall seconds, CPU seconds of this process): on a shared machine the wall time
    inflates with the other jobs' load, the CPU time much less."""
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t, time.process_time() - c


def write_csv(path: str, rows) -> None:
    """rows: a list of dicts with the same keys."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def peak_rss_mib() -> float:
    """This process's peak resident memory so far (VmHWM, MiB)."""
    with open("/proc/self/status") as f:
        kib = next(int(line.split()[1]) for line in f if line.startswith("VmHWM"))
    return kib / 1024.0
