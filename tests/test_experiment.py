"""Batched experiments over seeds (Section VI-B) and the `jcco experiment` command."""

import csv
import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jcco_jax
import reference as R
from jcco_jax.cli import main
from jcco_jax.core.team import decomposition_tables, stage_index, stage_value_tables
from jcco_jax.experiment import best_cost_by_count, random_instance, run_experiment, _random_params_batch
from jcco_jax._numerics import as_jax
from jcco_jax.errors import ProblemError


def test_instances_follow_section_vi_b():
    p = random_instance(4, "turn_based", n=3, H=6)
    q = random_instance(4, "turn_based", n=3, H=6)
    chex.assert_trees_all_equal(p.params, q.params)                       # a seed determines it
    r = random_instance(5, "turn_based", n=3, H=6)
    assert not np.allclose(p.params.A, r.params.A)
    P = p.params
    assert np.all((P.A >= 0.8) & (P.A <= 1.3)) and np.all((P.E >= 0.7) & (P.E <= 1.3))
    for h in range(6):
        for i in range(3):
            b = P.B[h, 0, i]
            assert (0.5 <= b <= 1.2) if i == h % 3 else b == 0.0
    assert np.all(np.diag(P.Sigma_1) >= 1.0) and np.all(np.diag(P.Sigma_1) <= 3.0)
    d = np.diagonal(P.Sigma_obs, axis1=1, axis2=2)
    assert np.all((d >= 0.5) & (d <= 2.0)) and np.count_nonzero(P.Sigma_obs - np.eye(3) * d[:, None, :]) == 0
    jcco_jax.structure.require_conditions(p)


def test_batched_over_seeds_equals_one_at_a_time():
    seeds = [1, 2, 3]
    batch = _random_params_batch(jnp.stack([jax.random.PRNGKey(s) for s in seeds]), "one_step_delay", 2, 4, 1, 1, 1)
    one = random_instance(1, "one_step_delay", n=2, H=4)
    info = jcco_jax.compile_structure(one)
    tab = decomposition_tables(info, one.alpha)
    layout = as_jax(info.layout)
    c_b, f_b = jax.jit(jax.vmap(stage_value_tables, in_axes=(0, None, None)))(batch, layout, stage_index(info, tab))
    bits = np.asarray(jcco_jax.schedule.index_to_bits(info, np.arange(info.n_schedules)))
    both = jax.jit(jax.vmap(jax.vmap(jcco_jax.control_cost, in_axes=(None, None, 0)), in_axes=(0, None, None)))(
        batch, layout, jnp.asarray(bits))
    one_tables = jax.jit(stage_value_tables)
    for k, s in enumerate(seeds):
        p = random_instance(s, "one_step_delay", n=2, H=4)
        c, f = one_tables(as_jax(p.params), layout, stage_index(info, tab))
        chex.assert_trees_all_close((c_b[k], f_b[k]), (c, f), rtol=1e-13)
        chex.assert_trees_all_close(both[k], jcco_jax.schedule.schedule_costs(p, bits), rtol=1e-13)


@pytest.mark.parametrize("structure", ["one_step_delay", "one_direction_one_step_delay"])
def test_best_cost_by_count_against_exhaustive(structure):
    p = random_instance(2, structure, n=3, H=3)
    info = jcco_jax.compile_structure(p)
    ex = jcco_jax.exhaustive_search(p, keep_all=True)
    bits = np.asarray(jcco_jax.schedule.index_to_bits(info, np.arange(info.n_schedules))).astype(int)
    counts = bits.sum(axis=1)
    tab = decomposition_tables(info, p.alpha)
    const, f = stage_value_tables(as_jax(p.params), as_jax(info.layout), stage_index(info, tab))
    by = best_cost_by_count(info, tab, float(const), np.asarray(f))
    for N in range(len(by)):
        assert by[N] == pytest.approx(ex.control_costs[counts == N].min(), rel=1e-10)


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp")
    code = main(["experiment", "--out", str(out), "--structures", "one_step_delay", "turn_based",
                 "single_controller", "--agents", "2", "--horizon", "3", "--alpha", "0.02", "0.2", "2",
                 "--seeds", "1-3", "--no-progress"])
    assert code == 0
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    return out, rows


def test_results_table(experiment):
    out, rows = experiment
    assert len(rows) == 3 * 3 * 3
    assert list(rows[0]) == ["structure", "seed", "alpha", "total_cost", "control_cost", "communication_cost",
                             "shared_elements", "schedule", "problem"]
    # every row against the Ho-Chu reference: the optimum over every schedule of its problem
    # file, the control cost of the reported schedule, and its price (alpha x elements)
    tables = {}
    for r in rows:
        p = jcco_jax.load_problem(out / r["problem"])
        key = (r["structure"], r["seed"])
        if key not in tables:
            tables[key] = R.all_schedule_costs(p)[:3]
        opts, bits, ctrl = tables[key]
        assert [tuple(o) for o in jcco_jax.compile_structure(p).options] == opts
        tot = ctrl + bits @ R.prices(p, opts)
        k = ["".join(map(str, b)) for b in bits].index(r["schedule"])
        assert float(r["total_cost"]) == pytest.approx(tot.min(), rel=1e-12)
        assert float(r["control_cost"]) == pytest.approx(ctrl[k], rel=1e-12)
        assert float(r["communication_cost"]) == pytest.approx(float(r["alpha"]) * bits[k].sum(), rel=1e-15)
        assert r["schedule"].count("1") == int(r["shared_elements"])
    for s in {(r["structure"], r["seed"]) for r in rows}:
        rs = sorted((r for r in rows if (r["structure"], r["seed"]) == s), key=lambda r: float(r["alpha"]))
        shared = [int(r["shared_elements"]) for r in rs]
        total = [float(r["total_cost"]) for r in rs]
        assert shared == sorted(shared, reverse=True)            # cheaper talk, more sharing
        assert total == sorted(total)                            # and a lower total cost
    assert {(out / name).read_bytes()[:8] for name in ("figure1.png", "figure2.png")} == {b"\x89PNG\r\n\x1a\n"}
    assert not [p for p in out.rglob(".jcco-*")]


def test_rows_resolve_with_jcco_solve(experiment, capsys):
    out, rows = experiment
    for r in rows[::7]:
        code = main(["solve", str(out / r["problem"]), "--json", "--method", "exhaustive", "--no-progress",
                     "--no-policy"])
        assert code == 0
        ans = json.loads(capsys.readouterr().out)
        assert ans["optimal"]["total_cost"] == pytest.approx(float(r["total_cost"]), rel=1e-9)
        assert "".join(map(str, ans["optimal"]["bits"])) == r["schedule"]


def test_vector_dimension_variant(tmp_path):
    rows = run_experiment(str(tmp_path), structures=["one_direction_one_step_delay"], agents=2, horizon=3,
                          alphas=[0.05, 1.0], seeds="1-2", figures=False, progress=False, dims=(2, 2, 1))
    assert len(rows) == 4
    for r in rows:
        p = jcco_jax.load_problem(tmp_path / r.problem)
        assert p.state_dim == 2 and p.obs_dims == (2, 2)
        ex = jcco_jax.exhaustive_search(p)
        assert ex.best_total == pytest.approx(r.total_cost, rel=1e-9)


def test_bad_experiment_options_are_one_line(tmp_path, capsys):
    for args, msg in ((["--seeds", "a-b"], "--seeds: expected a list"), (["--seeds", "5-1"], "--seeds: no seeds"),
                      (["--structures", "ring"], "--structures: unknown structure 'ring' (expected one of "),
                      (["--structures", "turn_base"], "--structures: unknown structure 'turn_base'; did you mean "
                                                     "'turn_based'?"),
                      (["--alpha", "-1"], "--alpha: prices must be >= 0")):
        code = main(["experiment", "--out", str(tmp_path / "x"), "--no-progress", *args])
        err = capsys.readouterr().err
        assert code == 2 and err.startswith("jcco: error: " + msg) and err.count("\n") == 1


def test_bad_experiment_arguments_are_named_as_the_api_names_them(tmp_path):
    """run_experiment's refusals name its own arguments (the CLI above prints the flags)."""
    for kw, msg in ((dict(seeds="a-b"), "seeds=: expected a list like 1-10 or 1,3,5, got 'a-b'"),
                    (dict(seeds="5-1"), "seeds=: no seeds in '5-1'"),
                    (dict(structures=["turn_base"]), "structures=: unknown structure 'turn_base'; did you mean "
                                                     "'turn_based'?"),
                    (dict(alphas=[-1.0]), "alphas=: prices must be >= 0")):
        with pytest.raises(ProblemError) as e:
            run_experiment(str(tmp_path / "x"), figures=False, progress=False, **kw)
        assert str(e.value).startswith(msg) and "--" not in str(e.value), str(e.value)


def test_relaxation_study(tmp_path, capsys):
    """`jcco experiment --relax`: gaps measured against the exact optima of the same run."""
    code = main(["experiment", "--out", str(tmp_path), "--structures", "one_step_delay", "--agents", "2",
                 "--horizon", "3", "--alpha", "0.05", "--seeds", "1-2", "--relax", "--relax-steps", "10",
                 "--relax-restarts", "3", "--no-progress"])
    assert code == 0
    assert "relaxation: exact optimum found on" in capsys.readouterr().out
    with open(tmp_path / "results.csv") as f:
        exact = {(r["seed"], r["alpha"]): r for r in csv.DictReader(f)}
    with open(tmp_path / "relax.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2
    for r in rows:
        e = exact[(r["seed"], r["alpha"])]
        assert float(r["exact_total"]) == float(e["total_cost"])
        assert float(r["improved_total"]) <= float(r["rounded_total"]) + 1e-12
        gap = float(r["relative_gap"])
        assert gap >= -1e-12 and (r["found_optimum"] == "1") == (gap <= 1e-9)
        # the improved schedule's cost is its exact cost
        p = jcco_jax.load_problem(tmp_path / e["problem"])
        bits = np.array([int(c) for c in r["improved_schedule"]])
        info = jcco_jax.compile_structure(p)
        tot = jcco_jax.schedule.schedule_costs(p, bits[None])[0] + bits @ info.layout.option_cost
        assert tot == pytest.approx(float(r["improved_total"]), rel=1e-12)
    for name in ("relax_gaps.png", "relax_curves.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
