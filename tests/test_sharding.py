"""Sharding over several devices: identical results to one device (4 forced host CPU devices).

Schedules (exhaustive search) and seeds (the experiment's stage tables) are checked here;
the relaxation's instances go through the same ``sharded_batch_map`` wrapper (not run here:
its compilation would double this test's time)."""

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
    # seeds over devices: the experiment's stage tables (3 seeds padded to 4)
    from jcco_jax.experiment import _random_params_batch, _seed_tables
    from jcco_jax.decomposition import decomposition_tables, stage_index
    from jcco_jax._numerics import as_jax
    keys = jax.numpy.stack([jax.random.PRNGKey(s) for s in (1, 2, 3)])
    batch = _random_params_batch(keys, "turn_based", 2, 3, 1, 1, 1)
    q = random_instance(1, "turn_based", n=2, H=3)
    info = jcco_jax.compile_structure(q)
    index = stage_index(info, decomposition_tables(info, q.alpha))
    t1 = _seed_tables(batch, as_jax(info.layout), index, 1)
    t4 = _seed_tables(batch, as_jax(info.layout), index, None)
    assert all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(t1, t4))
    print("OK", len(one.control_costs))
""")


def test_four_devices_identical_to_one(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    code = f"OUT = {str(tmp_path)!r}\n" + SCRIPT
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.startswith("OK")


def test_host_cores_as_devices_sets_the_flag_once():
    from jcco_jax.sharding import host_cores_as_devices

    env = {}
    assert host_cores_as_devices(env, cores=3) and env["XLA_FLAGS"] == "--xla_force_host_platform_device_count=3"
    env = {"XLA_FLAGS": "--xla_cpu_foo=1"}
    assert host_cores_as_devices(env, cores=2)
    assert env["XLA_FLAGS"] == "--xla_cpu_foo=1 --xla_force_host_platform_device_count=2"
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}                # the user's count is kept
    assert not host_cores_as_devices(env, cores=2) and env["XLA_FLAGS"].endswith("=4")
    env = {}
    assert not host_cores_as_devices(env, cores=1) and env == {}
