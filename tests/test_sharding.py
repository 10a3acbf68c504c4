"""Sharding over several devices against one device (4 forced host CPU devices).

Schedules (the exhaustive search: the same optimum, costs equal to rounding, since a 1024- and
a 4096-schedule batch may vectorise differently) and seeds (the experiment's stage tables,
bitwise identical) are checked here; the relaxation's instances go through the same
``sharded_batch_map`` wrapper (not run here: its compilation would double this test's time)."""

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
    p = random_instance(3, "one_step_delay", n=2, H=7, alpha=0.05)          # 16,384: the shared-prefix search
    one = jcco_jax.exhaustive_search(p, keep_all=True, chunk_size=4095, devices=1)
    four = jcco_jax.exhaustive_search(p, keep_all=True, chunk_size=4095)     # 4095 -> 4096, 1024 per device
    # the same program per schedule; the vectorised code of a 1024- and a 4096-schedule batch may
    # round differently in the last bit, so the costs agree to rounding and the optimum exactly
    rel = np.abs(one.control_costs - four.control_costs).max() / np.abs(one.control_costs).max()
    assert rel <= 4 * np.finfo(float).eps, rel
    assert np.array_equal(one.best_bits, four.best_bits)
    assert abs(one.best_total - four.best_total) <= 4 * np.finfo(float).eps * abs(one.best_total)
    print("REL", rel, np.count_nonzero(one.control_costs != four.control_costs))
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
    assert "OK" in res.stdout
    print(res.stdout)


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
