import json
import pathlib
import sys

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
PAPER_EXAMPLE = ROOT / "examples" / "paper_example.json"
SHARED_EXAMPLE = ROOT.parent / "shared" / "examples" / "paper_example.json"


@pytest.fixture(scope="session")
def paper_path():
    return PAPER_EXAMPLE


@pytest.fixture(scope="session")
def paper():
    import jcco_jax
    return jcco_jax.load_problem(PAPER_EXAMPLE)


@pytest.fixture(scope="session")
def paper_dict():
    return json.loads(PAPER_EXAMPLE.read_text())


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)
