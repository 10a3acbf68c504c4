"""Sharding over several devices against one device (4 forced host CPU devices).

Schedules (the exhaustive search: the same optimum, costs equal to rounding, since a 1024- and
a 4096-schedule batch may vectorise differently) and seeds (the experiment's stage tables,
bitwise identical) and the relaxation's instances (one optax search per instance, split over the
devices) are checked here, each in its own subprocess with 4 host devices, and all three again
with 2 processes of 2 devices each (``jax.distributed`` over gloo, as on several hosts)."""

import os
import socket
import subprocess
import sys
import textwrap

import numpy as np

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


RELAX_SCRIPT = textwrap.dedent("""
    import jax, numpy as np, optax
    jax.config.update("jax_enable_x64", True)
    assert jax.local_device_count() == 4, jax.local_devices()
    import jcco_jax
    from jcco_jax.experiment import random_instance
    probs = [random_instance(s, "turn_based", n=2, H=3, alpha=0.05) for s in (1, 2, 3)]   # 3 -> 4 devices
    kw = dict(steps=6, restarts=3, optimizer=optax.sgd(0.5), polish=False)
    one = jcco_jax.relax_search_batch(probs, devices=1, **kw)
    four = jcco_jax.relax_search_batch(probs, devices=4, **kw)   # padded to 4, one instance per device
    for a, b in zip(one, four):
        # the same program per instance (batch width 3 on one device, 1 per device on four)
        np.testing.assert_allclose(b.history, a.history, rtol=4 * np.finfo(float).eps, atol=0)
        np.testing.assert_allclose(b.weights, a.weights, rtol=0, atol=4 * np.finfo(float).eps)
        np.testing.assert_array_equal(b.rounded_bits, a.rounded_bits)
        assert b.rounded_total == a.rounded_total
    print("OK", [float(np.abs(a.history - b.history).max()) for a, b in zip(one, four)])
""")


def _run_on_four_devices(script):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "OK" in res.stdout
    print(res.stdout)


def test_four_devices_identical_to_one():
    _run_on_four_devices(SCRIPT)


def test_relaxation_instances_over_four_devices_equal_one():
    _run_on_four_devices(RELAX_SCRIPT)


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


MULTI_SCRIPT = textwrap.dedent("""
    import sys, jax, numpy as np
    pid, port, out = int(sys.argv[1]), sys.argv[2], sys.argv[3]
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address="localhost:" + port, num_processes=2, process_id=pid,
                               initialization_timeout=120)
    assert jax.process_count() == 2 and jax.local_device_count() == 2 and jax.device_count() == 4
    from common_multi import run
    np.savez(out + "/%d.npz" % pid, **run(devices=None))
    print("OK", pid)
""")

COMMON_MULTI = textwrap.dedent("""
    import jax, numpy as np, optax
    import jcco_jax
    from jcco_jax.experiment import random_instance, _random_params_batch, _seed_tables
    from jcco_jax.decomposition import decomposition_tables, stage_index
    from jcco_jax._numerics import as_jax

    def run(devices):
        p = random_instance(3, "one_step_delay", n=2, H=7, alpha=0.05)      # 16,384: shared prefixes
        s = jcco_jax.exhaustive_search(p, keep_all=True, chunk_size=4096, devices=devices)
        keys = jax.numpy.stack([jax.random.PRNGKey(k) for k in (1, 2, 3)])
        q = random_instance(1, "turn_based", n=2, H=3)
        info = jcco_jax.compile_structure(q)
        index = stage_index(info, decomposition_tables(info, q.alpha))
        const, f = _seed_tables(_random_params_batch(keys, "turn_based", 2, 3, 1, 1, 1), as_jax(info.layout),
                                index, devices)
        probs = [random_instance(k, "turn_based", n=2, H=3, alpha=0.05) for k in (1, 2, 3)]
        r = jcco_jax.relax_search_batch(probs, steps=6, restarts=3, optimizer=optax.sgd(0.5), polish=False,
                                        devices=devices)
        return dict(ctrl=s.control_costs, tot=s.total_costs, best=s.best_bits, best_total=s.best_total,
                    no_share=s.no_sharing_control, const=np.asarray(const), f=np.asarray(f),
                    hist=np.stack([x.history for x in r]), w=np.stack([x.weights for x in r]),
                    rounded=np.stack([x.rounded_bits for x in r]))
""")


def test_two_processes_of_two_devices_equal_one_device(tmp_path):
    (tmp_path / "common_multi.py").write_text(COMMON_MULTI)
    with socket.socket() as s:                     # a free port for the coordinator
        s.bind(("localhost", 0))
        port = str(s.getsockname()[1])
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    procs = [subprocess.Popen([sys.executable, "-c", MULTI_SCRIPT, str(i), port, str(tmp_path)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in (0, 1)]
    try:
        outs = [p.communicate(timeout=420) for p in procs]
    finally:
        for p in procs:
            p.kill()
    for p, (o, e) in zip(procs, outs):
        assert p.returncode == 0 and "OK" in o, e[-3000:]
    sys.path.insert(0, str(tmp_path))
    try:
        from common_multi import run
        one = run(devices=1)                       # this process: one device, no jax.distributed
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("common_multi", None)
    eps = np.finfo(float).eps
    for i in (0, 1):                               # every process has the whole, same answer
        got = np.load(tmp_path / f"{i}.npz")
        assert np.abs(got["ctrl"] - one["ctrl"]).max() <= 4 * eps * np.abs(one["ctrl"]).max()
        assert np.abs(got["tot"] - one["tot"]).max() <= 4 * eps * np.abs(one["tot"]).max()
        np.testing.assert_array_equal(got["best"], one["best"])
        assert abs(got["best_total"] - one["best_total"]) <= 4 * eps * abs(one["best_total"])
        assert got["no_share"] == one["no_share"]
        for key in ("const", "f", "hist", "w", "rounded"):
            np.testing.assert_array_equal(got[key], one[key])
