"""Sharding over several devices against one device (4 forced host CPU devices).

Schedules (the exhaustive search: the same optimum, costs equal to rounding, since a 1024- and
a 4096-schedule batch may vectorise differently) and seeds (the experiment's stage tables,
bitwise identical) and the relaxation's instances (one optax search per instance, split over the
devices, bitwise identical) are checked with 4 host devices in one process, and again with 2
processes of 2 devices each (``jax.distributed`` over gloo, as on several hosts); both against
a process with one device (``CASES``, written once).  Every one of these processes compiles
with XLA's default CPU emitters (tests/compile_settings.py: the suite's older emitters round a
batch of 4 and a batch of 1 per device differently in the last bit), so the one-device run is
a process of its own, started beside the four-device one."""

import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from compile_settings import default_emitters, with_flags

CASES = textwrap.dedent("""
    import jax, numpy as np, optax
    import jcco_jax
    from jcco_jax.experiment import random_instance, _random_params_batch, _seed_tables
    from jcco_jax.core.team import decomposition_tables, stage_index
    from jcco_jax._numerics import as_jax

    def run(devices):
        \"\"\"The three sharded batches: schedules, seeds, relaxation instances.\"\"\"
        p = random_instance(3, "one_step_delay", n=2, H=7, alpha=0.05)      # 16,384: shared prefixes
        s = jcco_jax.exhaustive_search(p, keep_all=True, chunk_size=4095, devices=devices)  # 4095 -> 4096
        keys = jax.numpy.stack([jax.random.PRNGKey(k) for k in (1, 2, 3)])    # 3 seeds padded to 4
        q = random_instance(1, "turn_based", n=2, H=3)
        info = jcco_jax.compile_structure(q)
        index = stage_index(info, decomposition_tables(info, q.alpha))
        const, f = _seed_tables(_random_params_batch(keys, "turn_based", 2, 3, 1, 1, 1), as_jax(info.layout),
                                index, devices)
        probs = [random_instance(k, "turn_based", n=2, H=3, alpha=0.05) for k in (1, 2, 3)]
        r = jcco_jax.relaxation.relax_search_batch(probs, steps=6, restarts=3, optimizer=optax.sgd(0.5), polish=False,
                                        devices=devices)
        return dict(ctrl=s.control_costs, tot=s.total_costs, best=s.best_bits, best_total=s.best_total,
                    no_share=s.no_sharing_control, const=np.asarray(const), f=np.asarray(f),
                    hist=np.stack([x.history for x in r]), w=np.stack([x.weights for x in r]),
                    rounded=np.stack([x.rounded_bits for x in r]))
""")

FOUR_SCRIPT = textwrap.dedent("""
    import sys, jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    assert jax.local_device_count() == 4, jax.local_devices()
    from jcco_jax.sharding import device_mesh
    assert device_mesh() is not None and device_mesh(1) is None
    from sharding_cases import run
    np.savez(sys.argv[1] + "/four.npz", **run(devices=None))
    print("OK")
""")

ONE_SCRIPT = textwrap.dedent("""
    import sys, jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    assert jax.local_device_count() == 1, jax.local_devices()
    from sharding_cases import run
    np.savez(sys.argv[1] + "/one.npz", **run(devices=1))
    print("OK")
""")


def _env(tmp_path, devices):
    """The subprocesses' environment: the cases on the path, ``devices`` host devices, the
    suite's flags but XLA's default emitters."""
    (tmp_path / "sharding_cases.py").write_text(CASES)
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    return with_flags(default_emitters(env), f"--xla_force_host_platform_device_count={devices}")


def _run_at_once(runs, timeout):
    """Start every (args, env) of ``runs`` at once; each must exit 0 and print OK."""
    procs = [subprocess.Popen([sys.executable, "-c"] + args, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for args, env in runs]
    try:
        outs = [p.communicate(timeout=timeout) for p in procs]
    finally:
        for p in procs:
            p.kill()
    for p, (o, e) in zip(procs, outs):
        assert p.returncode == 0 and "OK" in o, e[-3000:]


@pytest.fixture(scope="module")
def device_runs(tmp_path_factory):
    """The three batches in a four-device process and in a one-device process, the two run at
    once (once for the module's tests): the directory of four.npz and one.npz."""
    d = tmp_path_factory.mktemp("sharding-four")
    _run_at_once([([FOUR_SCRIPT, str(d)], _env(d, 4)), ([ONE_SCRIPT, str(d)], _env(d, 1))], timeout=600)
    return d


def _assert_same_as_one_device(tmp_path, names, one):
    """Each saved result against the one-device process's.  The search runs the same
    program per schedule, but a 1024- and a 4096-wide batch may round the last bit differently, so
    its costs agree to 4 eps and its optimum exactly; the seeds and the relaxation bitwise."""
    eps = np.finfo(float).eps
    for name in names:
        got = np.load(tmp_path / name)
        assert np.abs(got["ctrl"] - one["ctrl"]).max() <= 4 * eps * np.abs(one["ctrl"]).max()
        assert np.abs(got["tot"] - one["tot"]).max() <= 4 * eps * np.abs(one["tot"]).max()
        np.testing.assert_array_equal(got["best"], one["best"])
        assert abs(got["best_total"] - one["best_total"]) <= 4 * eps * abs(one["best_total"])
        assert got["no_share"] == one["no_share"]
        for key in ("const", "f", "hist", "w", "rounded"):
            np.testing.assert_array_equal(got[key], one[key])


def test_four_devices_identical_to_one(device_runs):
    _assert_same_as_one_device(device_runs, ["four.npz"], np.load(device_runs / "one.npz"))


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
    from sharding_cases import run
    np.savez(out + "/%d.npz" % pid, **run(devices=None))
    print("OK", pid)
""")


def test_two_processes_of_two_devices_equal_one_device(tmp_path, device_runs):
    with socket.socket() as s:                     # a free port for the coordinator
        s.bind(("localhost", 0))
        port = str(s.getsockname()[1])
    env = _env(tmp_path, 2)
    _run_at_once([([MULTI_SCRIPT, str(i), port, str(tmp_path)], env) for i in (0, 1)], timeout=420)
    # every process has the whole, same answer
    _assert_same_as_one_device(tmp_path, ["0.npz", "1.npz"], np.load(device_runs / "one.npz"))
