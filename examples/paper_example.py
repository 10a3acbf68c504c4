"""The paper's worked example (Section VI-A), step by step through the Python API.

    python examples/paper_example.py
"""

import pathlib

import numpy as np

import jcco_jax
import jcco_jax.answers

here = pathlib.Path(__file__).resolve().parent
problem = jcco_jax.load_problem(here / "paper_example.json")
for c in jcco_jax.check_conditions(problem):
    print(f"{c.name:40s} {'holds' if c.holds else 'FAILS: ' + c.reason}")

# Steps 1-3: cost every open-loop schedule with the CIB filter + Theorem 4 recursion
result = jcco_jax.exhaustive_search(problem, keep_all=True)
info = jcco_jax.compile_structure(problem)
bits = np.asarray(jcco_jax.schedule.index_to_bits(info, np.arange(info.n_schedules))).astype(int)
print("\nschedule  control cost   total cost")
for b, c, t in zip(bits, result.control_costs, result.total_costs):
    print(f"  {''.join(map(str, b))}    {c:10.6f}   {t:10.6f}")

# Step 4: the optimum and its optimal control strategy
solution = jcco_jax.solve(problem)
print()
print(jcco_jax.answers.solution_report(solution))

# Check the strategy by simulation on the true system
mc = jcco_jax.monte_carlo(problem, G_obs=solution.policy.G_obs, samples=200_000)
print(f"\nMonte Carlo control cost: {mc.mean:.3f} +- {mc.stderr:.3f} (reported {solution.control_cost:.3f})")
