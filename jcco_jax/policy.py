"""The optimal control strategy of a schedule, in the spec's two forms.

* expanded form (the paper's g~*): U_{i,h} = E~_{i,h} Theta_h + F~_{i,h} P~_{i,h}, with the
  CIB mean Theta_h written out as the linear function of the common information (common
  observations *and* common actions) that the filter computes;
* observation form (the paper's g^{a,*}): the actions substituted out, U = (I - K_U)^{-1} K_Y Y.

:func:`policy_matrices` is jitted and pure; :func:`optimal_policy` adds the bookkeeping.
"""

from __future__ import annotations

from typing import Dict, List, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ._numerics import RTOL, as_jax, x64
from .filter import cib_filter, stage_arrays
from .problem import Params, Problem
from .riccati import riccati
from .structure import InfoStructure, Layout, compile_structure, schedule_mask

__all__ = ["VariableMaps", "Policy", "variable_maps", "policy_matrices", "optimal_policy", "policy_terms"]


class VariableMaps(NamedTuple):
    """Maps from layout components to the variables Y_{j,t}, U_{j,t} (N = H dy + H du).

    JV: (H+1, n_V, N) V_{h+1} components (layout order) -> observation variables
    JZ: (H+1, n_Z, N) slot components of Z_h -> observation variables
    JU: (H+1, du, N)  U_h -> action variables (zero at stage 0)
    """

    JV: np.ndarray
    JZ: np.ndarray
    JU: np.ndarray


class Policy(NamedTuple):
    """A linear control strategy of all agents at all times.

    K:      (H du, H dy + H du) expanded form: U_h = K[h] @ [Y; U]  (rows time-major)
    G_obs:  (H du, H dy)        observation form: U = G_obs @ Y
    leak:   float               largest |gain| on a variable outside the agent's
                                information (zero up to rounding; a diagnostic)
    """

    K: np.ndarray
    G_obs: np.ndarray
    leak: float


def _y_index(info: InfoStructure, i: int, t: int) -> int:
    dy = sum(info.obs_dims)
    return (t - 1) * dy + sum(info.obs_dims[: i - 1])


def _u_index(info: InfoStructure, i: int, t: int) -> int:
    H, dy, du = info.horizon, sum(info.obs_dims), sum(info.control_dims)
    return H * dy + (t - 1) * du + sum(info.control_dims[: i - 1])


def variable_maps(info: InfoStructure) -> VariableMaps:
    H, dx = info.horizon, info.state_dim
    dys, dy, du = info.obs_dims, sum(info.obs_dims), sum(info.control_dims)
    N = H * dy + H * du
    JV = np.zeros((H + 1, info.n_V, N))
    JZ = np.zeros((H + 1, info.n_Z, N))
    JU = np.zeros((H + 1, du, N))
    for h in range(H + 1):
        off = 0
        for (i, t) in info.slots[h]:
            y0 = _y_index(info, i, t)
            for c in range(dys[i - 1]):
                JZ[h, dx + off + c, y0 + c] = 1.0
                JV[h, dx + dy + off + c, y0 + c] = 1.0
            off += dys[i - 1]
        if h < H:
            y0 = _y_index(info, 1, h + 1)
            JV[h, dx:dx + dy, y0:y0 + dy] = np.eye(dy)
        if h >= 1:
            u0 = _u_index(info, 1, h)
            JU[h, :, u0:u0 + du] = np.eye(du)
    JV = np.take_along_axis(JV, info.layout.perm[:, :, None], axis=1)  # layout's V order
    return VariableMaps(JV=JV, JZ=JZ, JU=JU)


@jax.jit
def policy_matrices(params: Params, layout: Layout, maps: VariableMaps, weights, rtol: float = RTOL):
    """Expanded-form coefficients of U_h on all variables, stages 1..H: (H, du, N), and c~_0."""
    stages = stage_arrays(params, layout)
    mask = schedule_mask(layout, weights)
    filt = cib_filter(stages, layout, mask, rtol=rtol, with_gain=True)
    ric = riccati(stages, layout, filt, params.Q1[-1], rtol)
    n_V = layout.sel.shape[2]

    def step(Psi, xs):
        T, Tu, G, sel, JV, JU = xs
        I_G = jnp.eye(n_V) - G
        Psi_next = sel @ (I_G @ (T @ Psi + Tu @ JU) + G @ JV)
        return Psi_next, Psi

    N = maps.JV.shape[-1]
    Psi0 = jnp.zeros((layout.sel.shape[1], N))
    _, Psi = jax.lax.scan(step, Psi0, (stages.T, stages.Tu, filt.G, layout.sel, maps.JV, maps.JU))
    # Psi[h]: Theta_h as a function of the variables, h = 0..H
    K = jnp.einsum("hrz,hzn->hrn", ric.Ehat - ric.F, Psi) + jnp.einsum("hrz,hzn->hrn", ric.F, maps.JZ)
    return K[1:], ric.c0


def _info_masks(info: InfoStructure, bits):
    """Per (agent, time): boolean masks over the variables of the expanded and observation forms."""
    H, n = info.horizon, info.agents
    dy, du = sum(info.obs_dims), sum(info.control_dims)
    N = H * dy + H * du
    ct = info.common_time(bits)
    exp, obs = {}, {}
    for h in range(1, H + 1):
        common = np.zeros(N, bool)
        for (j, t), c in ct.items():
            if t <= h and c is not None and c <= h:
                y0 = _y_index(info, j, t)
                common[y0:y0 + info.obs_dims[j - 1]] = True
        acts = np.zeros(N, bool)
        for j in range(1, n + 1):
            for t in range(1, h):
                a = info.action_common_time(j, t)
                if a is not None and a <= h:
                    u0 = _u_index(info, j, t)
                    acts[u0:u0 + info.control_dims[j - 1]] = True
        for i in range(1, n + 1):
            own = np.zeros(N, bool)
            for t in range(1, h + 1):
                y0 = _y_index(info, i, t)
                own[y0:y0 + info.obs_dims[i - 1]] = True
            obs[(i, h)] = common | own
            exp[(i, h)] = common | own | acts
    return exp, obs


@x64
def optimal_policy(problem: Problem, bits, info: Optional[InfoStructure] = None):
    """The optimal strategy of schedule ``bits``: (Policy, control cost c~_0)."""
    info = info or compile_structure(problem)
    maps = variable_maps(info)
    K, c0 = policy_matrices(as_jax(problem.params), as_jax(info.layout), as_jax(maps),
                            jnp.asarray(np.asarray(bits, np.float64)))
    H, dy, du = info.horizon, sum(info.obs_dims), sum(info.control_dims)
    K = np.asarray(K).reshape(H * du, H * dy + H * du)
    K_Y, K_U = K[:, : H * dy], K[:, H * dy:]
    G_obs = np.linalg.solve(np.eye(H * du) - K_U, K_Y)
    exp, obs = _info_masks(info, bits)
    leak = 0.0
    cu = np.concatenate([[0], np.cumsum(info.control_dims)]).astype(int)
    for (i, h), m in exp.items():
        rows = slice((h - 1) * du + cu[i - 1], (h - 1) * du + cu[i])
        leak = max(leak, float(np.max(np.abs(K[rows][:, ~m]), initial=0.0)),
                   float(np.max(np.abs(G_obs[rows][:, ~obs[(i, h)][: H * dy]]), initial=0.0)))
    return Policy(K=K, G_obs=G_obs, leak=leak), float(c0)


def policy_terms(problem: Problem, bits, policy: Policy, info: Optional[InfoStructure] = None) -> List[Dict]:
    """The spec's ``policy`` list: one entry per agent and time with both forms as terms.

    Each form lists every variable of the agent's information in that form, ordered by
    (time, Y before U, agent), with its gain (a d_u^i x dim matrix, possibly zero).
    """
    info = info or compile_structure(problem)
    H, n = info.horizon, info.agents
    du = sum(info.control_dims)
    cu = np.concatenate([[0], np.cumsum(info.control_dims)]).astype(int)
    exp, obs = _info_masks(info, bits)
    out = []
    for h in range(1, H + 1):
        for i in range(1, n + 1):
            rows = slice((h - 1) * du + cu[i - 1], (h - 1) * du + cu[i])

            def terms(mask, M, with_u):
                res = []
                keys = []
                for t in range(1, h + 1):
                    for j in range(1, n + 1):
                        y0 = _y_index(info, j, t)
                        if mask[y0]:
                            keys.append((t, 0, j, "Y", y0, info.obs_dims[j - 1]))
                        if with_u:
                            u0 = _u_index(info, j, t)
                            if mask[u0]:
                                keys.append((t, 1, j, "U", u0, info.control_dims[j - 1]))
                for (t, _, j, var, c0, dim) in sorted(keys):
                    res.append({"variable": var, "agent": j, "time": t,
                                "gain": M[rows, c0:c0 + dim].tolist()})
                return res

            out.append({
                "agent": i, "time": h,
                "observation_form": terms(obs[(i, h)], policy.G_obs, False),
                "expanded_form": terms(exp[(i, h)], policy.K, True),
            })
    return out
