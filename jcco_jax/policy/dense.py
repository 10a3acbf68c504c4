"""The dense forms of the optimal strategy of a schedule (the spec's two forms).

* expanded form (the paper's g~*): U_{i,h} = E~_{i,h} Theta_h + F~_{i,h} P~_{i,h}, with the
  CIB mean Theta_h written out as the linear function of the common information (common
  observations *and* common actions) that the filter computes;
* observation form (the paper's g^{a,*}): the actions substituted out, U = (I - K_U)^{-1} K_Y Y.

Both grow as H^2 gains over all past variables (:mod:`.size` estimates them before anything
is allocated).  :func:`policy_matrices` is jitted/pure; :func:`optimal_policy` adds the
bookkeeping.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..programs import entry, older_emitters_jit
from .._numerics import RTOL, as_jax, block_offsets, x64
from ..core.filter import cib_filter, stage_arrays
from ..problem import Params, Problem
from ..core.riccati import riccati
from ..structure import InfoStructure, Layout, schedule_mask
from ..prepared import prepared
from ..types import Arr, Float

__all__ = ['VariableMaps', 'Policy', 'y_index', 'u_index', 'variable_maps', 'policy_matrices', 'info_masks', 'optimal_policy']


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

    K: Float[Arr, "H*du H*dy+H*du"]
    G_obs: Float[Arr, "H*du H*dy"]
    leak: float


def y_index(info: InfoStructure, i: int, t: int) -> int:
    dy = sum(info.obs_dims)
    return (t - 1) * dy + sum(info.obs_dims[: i - 1])


def u_index(info: InfoStructure, i: int, t: int) -> int:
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
            y0 = y_index(info, i, t)
            for c in range(dys[i - 1]):
                JZ[h, dx + off + c, y0 + c] = 1.0
                JV[h, dx + dy + off + c, y0 + c] = 1.0
            off += dys[i - 1]
        if h < H:
            y0 = y_index(info, 1, h + 1)
            JV[h, dx:dx + dy, y0:y0 + dy] = np.eye(dy)
        if h >= 1:
            u0 = u_index(info, 1, h)
            JU[h, :, u0:u0 + du] = np.eye(du)
    JV = np.take_along_axis(JV, info.layout.perm[:, :, None], axis=1)  # layout's V order
    return VariableMaps(JV=JV, JZ=JZ, JU=JU)


class _PsiStage(NamedTuple):
    """One stage of the scan of :func:`policy_matrices` (leading axis H+1 when stacked).

    T:   (n_V, n_Z)   V_{h+1} from Theta_h (stage_arrays' T, permuted V order)
    Tu:  (n_V, du)    V_{h+1} from U_h
    G:   (n_V, n_V)   the filter's gain
    sel: (n_Z, n_V)   selection V_{h+1} -> Z_{h+1}
    JV:  (n_V, N)     V_{h+1} on the variables
    JU:  (du, N)      U_h on the variables
    """

    T: Float[Arr, "nV nZ"]
    Tu: Float[Arr, "nV du"]
    G: Float[Arr, "nV nV"]
    sel: Float[Arr, "nZ nV"]
    JV: Float[Arr, "nV N"]
    JU: Float[Arr, "du N"]


def policy_matrices(params: Params, layout: Layout, maps: VariableMaps, weights, rtol: float = RTOL):
    """Expanded-form coefficients of U_h on all variables, stages 1..H: (H, du, N), and c~_0."""
    stages = stage_arrays(params, layout)
    mask = schedule_mask(layout, weights)
    filt = cib_filter(stages, layout, mask, rtol=rtol, with_gain=True)
    ric = riccati(stages, layout, filt, params.Q1[-1], rtol)
    n_V = layout.sel.shape[2]

    def step(Psi, st: _PsiStage):
        I_G = jnp.eye(n_V) - st.G
        Psi_next = st.sel @ (I_G @ (st.T @ Psi + st.Tu @ st.JU) + st.G @ st.JV)
        return Psi_next, Psi

    N = maps.JV.shape[-1]
    Psi0 = jnp.zeros((layout.sel.shape[1], N))
    _, Psi = jax.lax.scan(step, Psi0, _PsiStage(T=stages.T, Tu=stages.Tu, G=filt.G, sel=layout.sel,
                                                     JV=maps.JV, JU=maps.JU))
    # Psi[h]: Theta_h as a function of the variables, h = 0..H
    K = jnp.einsum("hrz,hzn->hrn", ric.Ehat - ric.F, Psi) + jnp.einsum("hrz,hzn->hrn", ric.F, maps.JZ)
    return K[1:], ric.c0


policy_matrices = older_emitters_jit(policy_matrices)    # one run per solve: compiled for a fast compile


def info_masks(info: InfoStructure, bits):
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
                y0 = y_index(info, j, t)
                common[y0:y0 + info.obs_dims[j - 1]] = True
        acts = np.zeros(N, bool)
        for j in range(1, n + 1):
            for t in range(1, h):
                a = info.action_common_time(j, t)
                if a is not None and a <= h:
                    u0 = u_index(info, j, t)
                    acts[u0:u0 + info.control_dims[j - 1]] = True
        for i in range(1, n + 1):
            own = np.zeros(N, bool)
            for t in range(1, h + 1):
                y0 = y_index(info, i, t)
                own[y0:y0 + info.obs_dims[i - 1]] = True
            obs[(i, h)] = common | own
            exp[(i, h)] = common | own | acts
    return exp, obs


@entry
@x64
def optimal_policy(problem: Problem, bits, info: Optional[InfoStructure] = None):
    """The optimal strategy of schedule ``bits`` in both dense forms, with its cost.

    Memory ~ H^2 (refused in one line where the tables would not fit: use
    :func:`policy_recursion`).

    Args:
        problem: a validated problem.
        bits: (k,) 0/1 schedule in the spec's option order.
        info: the compiled structure, if the caller has it.

    Returns:
        (:class:`Policy` with the expanded form ``K`` and the observation form ``G_obs``
        (U = G_obs @ Y, time-major), the optimal control cost c~_0 of the schedule).

    Example:
        >>> import jcco_jax
        >>> p = jcco_jax.load_problem("examples/paper_example.json")
        >>> policy, c0 = jcco_jax.optimal_policy(p, [1, 0, 0, 1])
        >>> policy.G_obs.shape, round(float(c0), 3)
        ((4, 4), 45.947)
    """
    c = prepared(problem, check=False, info=info)
    problem, info = c.problem, c.info
    maps = variable_maps(info)
    K, c0 = policy_matrices(c.params, c.layout, as_jax(maps),
                            jnp.asarray(np.asarray(bits, np.float64)))
    H, dy, du = info.horizon, sum(info.obs_dims), sum(info.control_dims)
    K = np.asarray(K).reshape(H * du, H * dy + H * du)
    K_Y, K_U = K[:, : H * dy], K[:, H * dy:]
    G_obs = np.linalg.solve(np.eye(H * du) - K_U, K_Y)
    exp, obs = info_masks(info, bits)
    leak = 0.0
    cu = block_offsets(info.control_dims)
    for (i, h), m in exp.items():
        rows = slice((h - 1) * du + cu[i - 1], (h - 1) * du + cu[i])
        leak = max(leak, float(np.max(np.abs(K[rows][:, ~m]), initial=0.0)),
                   float(np.max(np.abs(G_obs[rows][:, ~obs[(i, h)][: H * dy]]), initial=0.0)))
    return Policy(K=K, G_obs=G_obs, leak=leak), float(c0)
