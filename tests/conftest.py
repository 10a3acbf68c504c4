import json
import os
import pathlib
import shutil
import sys
import tempfile
import zlib

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import compile_settings  # noqa: E402

# The suite is bound by XLA compilation: it compiles with XLA's optimisation passes off and
# XLA's older CPU emitters (tests/compile_settings.py), and so do the subprocesses it starts,
# except those that run as a user would (compile_settings.user_env).  JCCO_TEST_OPTIMIZE=1
# runs the whole suite with XLA's defaults (docs/testing.md).
compile_settings.apply()


def pytest_configure(config):
    """One persistent XLA compilation cache per test run, made by the controlling process and
    shared (through the environment) by the xdist workers and the CLI/sharding subprocesses:
    the suite is bound by compilation, and the processes compile many of the same programs.
    Its writes are whole or nothing (jcco_jax.cache.atomic_cache_writes: two workers never
    read half an entry).  It starts empty on every run (CI sees no cache from an earlier run)
    and is removed at the end."""
    if not hasattr(config, "workerinput") and "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        config._jcco_cache = tempfile.mkdtemp(prefix="jcco-jax-test-xla-cache-")
        os.environ["JAX_COMPILATION_CACHE_DIR"] = config._jcco_cache
        os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.1"
    if "JAX_COMPILATION_CACHE_DIR" in os.environ:
        from jcco_jax.cache import atomic_cache_writes
        jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
        jax.config.update("jax_persistent_cache_min_compile_time_secs",
                          float(os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")))
        atomic_cache_writes()


#: The test files that take longest (measured with ``--durations=0``, 2026-12-25: 75-165 s of
#: a worker each), longest first.  The two workers take files in collection order (``-n 2 --dist
#: loadfile --no-loadscope-reorder``, pyproject.toml), so these start first and the short files fill
#: the end: by xdist's default order (most tests first) the 119 s of test_transforms.py came
#: last and one worker ran alone for a minute.  A file not listed keeps its place after them.
LONGEST_FIRST = ("test_bounded.py", "test_stage_perspective.py", "test_relaxation.py", "test_latent.py",
                 "test_transforms.py", "test_certificates.py", "test_cli.py", "test_frontier.py",
                 "test_sharding.py", "test_window_dual.py")


def pytest_collection_modifyitems(config, items):
    """Longest files first (:data:`LONGEST_FIRST`), the rest in their collected order."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))      # a stable sort


def pytest_report_header(config):
    """How this run compiles (tests/compile_settings.py), so that a probe that failed shows."""
    return compile_settings.describe()


def pytest_unconfigure(config):
    d = getattr(config, "_jcco_cache", None)
    if d:
        shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(autouse=True, scope="module")
def _bounded_programs():
    """The suite's workers are long-lived processes like a user's: the library bounds their
    compiled programs at each of its calls (jcco_jax.programs); tests that compile the core's
    kernels directly are bounded here, between modules."""
    from jcco_jax import programs
    programs.keep_room()
    yield

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAPER_EXAMPLE = ROOT / "examples" / "paper_example.json"


@pytest.fixture(scope="session")
def paper_path():
    return PAPER_EXAMPLE


@pytest.fixture(scope="session")
def paper():
    """The paper example, loaded by the library; the reference reads the same file itself
    (reference.register: its functions use their own parse of it)."""
    import jcco_jax
    import reference
    p = jcco_jax.load_problem(PAPER_EXAMPLE)
    reference.register(p, reference.parse_problem(PAPER_EXAMPLE))
    return p


@pytest.fixture(scope="session")
def paper_ref():
    """The reference's own parse of the paper example file."""
    import reference
    return reference.parse_problem(PAPER_EXAMPLE)


@pytest.fixture(scope="session")
def paper_dict():
    return json.loads(PAPER_EXAMPLE.read_text())


def seed_of(name: str) -> int:
    """A test's own seed: CRC-32 of its name (different tests draw different problems, a test
    draws the same ones on every run)."""
    return zlib.crc32(name.encode())


@pytest.fixture
def seed(request):
    return seed_of(request.node.nodeid)


@pytest.fixture
def rng(seed):
    return np.random.default_rng(seed)
