"""Your own system into jcco_jax: the README's two snippets, from NumPy and from python-control.

Each block between the ``# ---`` lines runs on its own (tests/test_construct.py runs them as
written); together: ``python examples/own_system.py`` (writes my_system.json in the current
folder).  docs/format.md describes the problem file; docs/conditions.md the conditions checked.
"""

# --- from NumPy ---------------------------------------------------------------------------
import numpy as np
import jcco_jax

# three agents on a chain: agent i moves state i, measures state i and (half) its neighbour's
A = np.array([[0.9, 0.2, 0.0], [0.1, 0.8, 0.2], [0.0, 0.1, 0.9]])
B = np.eye(3)                                                       # column i: agent i's input
C = np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 0.5], [0.5, 0.0, 1.0]])   # row i: agent i's sensor
problem = jcco_jax.from_matrices(
    A, B, C, control_dims=[1, 1, 1], obs_dims=[1, 1, 1],
    W=0.5 * np.eye(3), V=np.diag([1.0, 2.0, 1.0]), Q=np.eye(3), R=np.eye(3), Sigma_1=np.eye(3),
    horizon=6, baseline="one_step_delay", alpha=0.05)
for c in jcco_jax.check_conditions(problem):
    print(f"{c.name}: {'holds' if c.holds else 'FAILS: ' + c.fix}")
sol = jcco_jax.solve(problem)
shares = [(o.agent, o.label_time, o.share_time) for b, o in zip(sol.bits, sol.info.options) if b]
print(f"J = {sol.total_cost:.4f} (control {sol.control_cost:.4f}); shares (agent, label, time): {shares}")
jcco_jax.save_problem(problem, "my_system.json")          # then: jcco solve my_system.json

# --- from python-control ------------------------------------------------------------------
import control
import numpy as np
import jcco_jax

plant = control.ss([[0.9, 0.2, 0.0], [0.1, 0.8, 0.2], [0.0, 0.1, 0.9]], np.eye(3),
                   [[1.0, 0.5, 0.0], [0.0, 1.0, 0.5], [0.5, 0.0, 1.0]], 0, dt=0.1,
                   inputs=["u1", "u2", "u3"], outputs=["y1", "y2", "y3"], name="chain")
problem = jcco_jax.from_statespace(
    plant, inputs=["u1", "u2", "u3"], outputs=["y1", "y2", "y3"],   # agent i: input u_i, output y_i
    W=0.5 * np.eye(3), V=np.diag([1.0, 2.0, 1.0]), Q=np.eye(3), R=np.eye(3), Sigma_1=np.eye(3),
    horizon=6, alpha=0.05)
sol = jcco_jax.solve(problem)
K = jcco_jax.policy_gains(sol)          # controller: xi+ = A[h] xi + B[h] y,  u = C[h] xi + D[h] y
rng = np.random.default_rng(0)
x, xi = rng.multivariate_normal(np.zeros(3), np.eye(3)), np.zeros(K.A.shape[1])
for h in range(problem.horizon):        # one closed-loop run on the plant, noise as declared
    y = plant.C @ x + rng.normal(0.0, np.sqrt([1.0, 2.0, 1.0]))
    u = K.C[h] @ xi + K.D[h] @ y
    xi = K.A[h] @ xi + K.B[h] @ y
    x = plant.A @ x + plant.B @ u + rng.normal(0.0, np.sqrt(0.5), 3)
print(f"J = {sol.total_cost:.4f}; state after {problem.horizon} steps: {np.round(x, 3)}")
