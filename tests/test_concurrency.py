"""Concurrent use is safe: two ``jcco`` processes with one cache folder and one
``-o`` target corrupt neither, and a process killed mid-write leaves the previous file whole.
"""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

import compile_settings
from jcco_jax import cache
from jcco_jax._io import write_atomic

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _env(cache_dir):
    env = compile_settings.with_flags(dict(os.environ), "")
    env.update(JAX_COMPILATION_CACHE_DIR=str(cache_dir), JAX_PLATFORMS="cpu", PYTHONPATH=ROOT)
    env.pop("JCCO_NO_CACHE", None)
    return env


def _cache_entries(d):
    return sorted(f for f in os.listdir(d) if not f.startswith("."))


def test_two_processes_one_cache_and_one_output(tmp_path, paper_path):
    """Both answer, the output is one whole answer (the last writer's), and every cache entry
    the two wrote loads in a third process without a warning of a bad entry."""
    d, out = tmp_path / "xla", tmp_path / "answer.json"
    cmd = [sys.executable, "-m", "jcco_jax", "solve", str(paper_path), "--json", "-o", str(out)]
    procs = [subprocess.Popen(cmd, env=_env(d), stdout=subprocess.PIPE, stderr=subprocess.PIPE) for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [e.decode()[-2000:] for _, e in outs]
    ans = json.loads(out.read_text())
    assert ans["format"] == "jcco-solution/1" and ans["optimal"]["bits"] == [1, 0, 0, 1]
    assert all(json.loads(o)["optimal"] == ans["optimal"] for o, _ in outs)
    assert _cache_entries(d), "the processes wrote no cache entry"
    assert not [f for f in os.listdir(d) if f.startswith(".jcco-")], "a temporary file was left"
    third = subprocess.run(cmd[:-2], env=_env(d), capture_output=True, text=True, timeout=600)
    assert third.returncode == 0 and "rror" not in third.stderr, third.stderr[-2000:]


def test_a_cache_write_that_dies_leaves_no_entry(tmp_path, monkeypatch):
    """JAX's own ``put`` writes in place: a death mid-write leaves a truncated entry that
    every later process rejects.  With the library's writes the entry is whole or absent."""
    from jax._src import lru_cache
    monkeypatch.setattr(lru_cache.LRUCache, "put", lru_cache.LRUCache.put)   # restored after the test
    assert cache.atomic_cache_writes()
    c = lru_cache.LRUCache(str(tmp_path), max_size=-1)
    value = os.urandom(1 << 20)

    def dies(src, dst):
        raise KeyboardInterrupt("killed before the rename")

    monkeypatch.setattr(os, "replace", dies)
    with pytest.raises(KeyboardInterrupt):
        c.put("k1", value)
    monkeypatch.undo()
    assert _cache_entries(tmp_path) == [] and os.listdir(tmp_path) == []     # nothing, not half of it
    monkeypatch.setattr(lru_cache.LRUCache, "put", lru_cache.LRUCache.put)
    assert cache.atomic_cache_writes()
    c.put("k1", value)
    assert c.get("k1") == value
    c.put("k1", b"other")                      # an existing entry is never rewritten (as JAX does)
    assert c.get("k1") == value


def test_a_process_killed_mid_write_leaves_the_previous_file(tmp_path):
    """A writer killed at a random moment while rewriting the file over and over: the file
    is always one whole version (write_atomic: temporary file, then rename)."""
    target = tmp_path / "out.json"
    write_atomic(target, json.dumps({"version": -1, "pad": "x" * 10}))
    script = textwrap.dedent(f"""
        import json, sys
        sys.path.insert(0, {ROOT!r})
        from jcco_jax._io import write_atomic
        for v in range(10 ** 6):
            write_atomic({str(target)!r}, json.dumps({{"version": v, "pad": "x" * (1 << 22)}}))
            print(v, flush=True)
    """)
    for delay in (0.3, 0.7, 1.1):
        p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE)
        p.stdout.readline()                    # one version written: killed while writing later ones
        time.sleep(delay)
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=60)
        ans = json.loads(target.read_text())   # whole: it parses, and its padding is complete
        assert ans["version"] >= 0 and len(ans["pad"]) == 1 << 22
