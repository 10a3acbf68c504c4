"""A platoon of cars as a JCCO problem: the issue's "a user's first model".

    python examples/platoon.py [--cars 4] [--horizon 30] [--alpha 0.02] [--out platoon.json]
    jcco solve platoon.json

Car i has a position and a velocity (d_x = 2 x cars), accelerates by its own input, and
measures the gap to the car ahead with noise (the leader, car 1, ranges the last car: every
car's motion is seen by two cars, as Assumption 3 asks).  The baseline
is a one-step delay (every measurement reaches the others one step later); sharing a
measurement at once costs ``alpha``.  Cars x horizon sharing options (4 cars, 30 steps: 120).
"""

import argparse

import numpy as np

import jcco_jax


def platoon(cars: int = 4, horizon: int = 30, alpha: float = 0.2, dt: float = 0.5):
    """The platoon problem: ``cars`` agents, state (p_1, v_1, ..., p_n, v_n)."""
    d = 2 * cars
    A = np.eye(d)
    B = np.zeros((d, cars))
    C = np.zeros((cars, d))
    for i in range(cars):
        A[2 * i, 2 * i + 1] = dt                       # p += v dt
        B[2 * i, i], B[2 * i + 1, i] = 0.5 * dt ** 2, dt
        C[i, 2 * i] = -1.0                             # the gap to the car ahead (the leader: to the last)
        C[i, 2 * ((i - 1) % cars)] += 1.0
    W = np.kron(np.eye(cars), np.diag([0.01, 0.1]))    # road and engine disturbances
    Q = np.zeros((d, d))
    for i in range(cars):                              # keep the gaps and the speeds together
        e = np.zeros(d)
        e[2 * i] = -1.0
        if i > 0:
            e[2 * (i - 1)] = 1.0
        Q += np.outer(e, e)
        Q[2 * i + 1, 2 * i + 1] += 0.1
    return jcco_jax.from_matrices(
        A, B, C, control_dims=[1] * cars, obs_dims=[1] * cars, W=W, V=0.05 * np.eye(cars), Q=Q,
        R=0.1 * np.eye(cars), Sigma_1=np.eye(d), horizon=horizon, baseline="one_step_delay", alpha=alpha,
        name=f"platoon of {cars} cars, {horizon} steps")


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--cars", type=int, default=4)
    ap.add_argument("--horizon", type=int, default=30)
    ap.add_argument("--alpha", type=float, default=0.2)
    ap.add_argument("--out", default="platoon.json")
    a = ap.parse_args()
    jcco_jax.save_problem(platoon(a.cars, a.horizon, a.alpha), a.out)
    print(f"wrote {a.out}: then  jcco solve {a.out}")
