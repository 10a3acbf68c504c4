"""Sharding over several devices: identical results to one device (4 forced host CPU devices)."""

import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    assert jax.local_device_count() == 4, jax.local_devices()
    import jcco_jax
    from jcco_jax.experiment import random_instance
    from jcco_jax.sharding import device_mesh
    assert device_mesh() is not None and device_mesh(1) is None
    p = random_instance(3, "one_step_delay", n=2, H=4, alpha=0.05)
    one = jcco_jax.exhaustive_search(p, keep_all=True, chunk_size=7, devices=1)
    four = jcco_jax.exhaustive_search(p, keep_all=True, chunk_size=7)        # 7 -> 8 per chunk, 2 per device
    assert np.array_equal(one.control_costs, four.control_costs), np.abs(one.control_costs - four.control_costs).max()
    assert np.array_equal(one.best_bits, four.best_bits) and one.best_total == four.best_total
    # instances (seeds) over devices: the experiment's stage tables and the relaxation search
    rows1 = jcco_jax.experiment.run_experiment(OUT + "/a", structures=["turn_based"], agents=2, horizon=3,
                                               alphas=[0.1], seeds="1-3", figures=False, progress=False, devices=1)
    rows4 = jcco_jax.experiment.run_experiment(OUT + "/b", structures=["turn_based"], agents=2, horizon=3,
                                               alphas=[0.1], seeds="1-3", figures=False, progress=False)
    assert [(r.total_cost, r.schedule) for r in rows1] == [(r.total_cost, r.schedule) for r in rows4]
    probs = [random_instance(s, "turn_based", n=2, H=3, alpha=0.1) for s in (1, 2, 3)]
    r1 = jcco_jax.relax_search_batch(probs, steps=10, restarts=2, devices=1)
    r4 = jcco_jax.relax_search_batch(probs, steps=10, restarts=2)
    for a, b in zip(r1, r4):
        # the per-device batch shape differs (3 instances vs 1 per device): XLA may vectorise
        # differently, so agreement is to rounding, and the schedules are the same
        d = np.abs(a.history - b.history).max() / np.abs(a.history).max()
        assert d < 1e-12, d
        assert np.array_equal(a.improved_bits, b.improved_bits) and abs(a.improved_total - b.improved_total) < 1e-12
    print("OK", len(one.control_costs))
""")


def test_four_devices_identical_to_one(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    code = f"OUT = {str(tmp_path)!r}\n" + SCRIPT
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.startswith("OK")
