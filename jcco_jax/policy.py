"""The optimal control strategy of a schedule, in the spec's two forms.

* expanded form (the paper's g~*): U_{i,h} = E~_{i,h} Theta_h + F~_{i,h} P~_{i,h}, with the
  CIB mean Theta_h written out as the linear function of the common information (common
  observations *and* common actions) that the filter computes;
* observation form (the paper's g^{a,*}): the actions substituted out, U = (I - K_U)^{-1} K_Y Y;
* the recursive form (:func:`policy_recursion`): per time the CIB filter's gains, which
  update the common estimate Theta_h = E[Z_h | C_h], and the control gains on Theta_h and
  on each agent's private innovation.  O(H) memory (for a bounded number of possibly
  private observations per time), where both dense forms grow as H^2 gains over all past
  variables (:func:`dense_policy_bytes` estimates their size before anything is allocated).

:func:`policy_matrices` and :func:`recursion_arrays` are jitted/pure; :func:`optimal_policy`
and :func:`policy_recursion` add the bookkeeping.
"""

from __future__ import annotations

from typing import Dict, List, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .programs import entry
from ._numerics import RTOL, as_jax, x64
from .errors import ProblemError
from .core.filter import cib_filter, stage_arrays
from .problem import Params, Problem
from .core.riccati import riccati
from .structure import InfoStructure, Layout, compile_structure, schedule_mask
from .types import Arr, Float, Int

__all__ = ["VariableMaps", "Policy", "variable_maps", "policy_matrices", "optimal_policy", "policy_terms",
           "PolicyRecursion", "recursion_arrays", "slot_index", "policy_recursion",
           "recursion_controls", "batch_controls", "recursion_gains", "recursion_monte_carlo", "dense_policy_bytes",
           "recursion_bytes", "require_dense_policy_fits", "ControllerGains", "policy_gains"]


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


# ----------------------------------------------------------------------------- the recursive form


class PolicyRecursion(NamedTuple):
    """The optimal strategy as a recursion, times h = 1..H (index h - 1); a pytree of arrays.

    With Z_h = [X_h; s_h], s_h the observations that may still be private at h (their
    values; ``slot_index`` names them) and Theta_h = E[Z_h | C_h] the common estimate
    (Theta_0 = 0, U_0 = 0, s_0 = 0):

        Theta_h = estimate_prev[h] Theta_{h-1} + control_prev[h] U_{h-1}
                  + observation[h] Y_h + slot_prev[h] s_{h-1}                 (CIB filter)
        U_h     = common_gain[h] Theta_h + private_gain[h] (s_h - Theta_h[dx:])

    Agent i's rows of ``private_gain`` are nonzero only on agent i's own slots (its private
    information); ``observation`` and ``slot_prev`` only on what becomes common at h, and
    ``control_prev`` only on useful (common) actions, so every agent can run the filter.
    Shapes (n_Z = dx + D_s, padded over time; padding rows and columns are zero):

    estimate_prev: (H, n_Z, n_Z);  control_prev: (H, n_Z, du);  observation: (H, n_Z, dy);
    slot_prev: (H, n_Z, D_s);  common_gain: (H, du, n_Z);  private_gain: (H, du, D_s);
    slot_index: (H, D_s) int, position (t-1) dy + (offset of agent i) + c of component c of
    slot Y_{i,t} in the time-major observation vector, -1 for padding;  control_cost: ()
    the optimal expected control cost c~_0 of the schedule.
    """

    estimate_prev: Float[Arr, "H nZ nZ"]
    control_prev: Float[Arr, "H nZ du"]
    observation: Float[Arr, "H nZ dy"]
    slot_prev: Float[Arr, "H nZ Ds"]
    common_gain: Float[Arr, "H du nZ"]
    private_gain: Float[Arr, "H du Ds"]
    slot_index: Int[Arr, "H Ds"]
    control_cost: Float[Arr, ""]


def slot_index(info: InfoStructure) -> np.ndarray:
    """(H, D_s) int: the observation (flat time-major index) of every slot component of Z_h."""
    H, dx = info.horizon, info.state_dim
    D_s = info.n_Z - dx
    dy = sum(info.obs_dims)
    cy = np.concatenate([[0], np.cumsum(info.obs_dims)]).astype(int)
    out = -np.ones((H, D_s), np.int64)
    for h in range(1, H + 1):
        off = 0
        for (i, t) in info.slots[h]:
            d = info.obs_dims[i - 1]
            out[h - 1, off:off + d] = (t - 1) * dy + cy[i - 1] + np.arange(d)
            off += d
    return out


def recursion_arrays(params: Params, layout: Layout, weights, slot_idx, rtol: float = RTOL) -> PolicyRecursion:
    """The recursive form of the optimal strategy of schedule ``weights`` (k,) (pure, jittable).

    slot_idx: (H, D_s) int from :func:`slot_index`.  Work and memory O(H n_V^2).
    """
    stages = stage_arrays(params, layout)
    mask = schedule_mask(layout, weights)
    filt = cib_filter(stages, layout, mask, rtol=rtol, with_gain=True)
    ric = riccati(stages, layout, filt, params.Q1[-1], rtol)
    n_V = layout.sel.shape[2]
    n_Z = layout.sel.shape[1]
    dx = params.A.shape[-1]
    dy = n_V - n_Z
    H = params.A.shape[0]
    sel, G = layout.sel[:H], filt.G[:H]                       # stages 0..H-1 give Theta_1..Theta_H
    M = sel @ (jnp.eye(n_V) - G)                              # (H, n_Z, n_V)
    L = sel @ G                                               # gains on V_{h+1}, layout order
    inv = jnp.argsort(layout.perm[:H], axis=1)
    L = jnp.take_along_axis(L, inv[:, None, :], axis=2)       # V_{h+1} = [X; Y_{h+1}; slots of Z_h]
    return PolicyRecursion(estimate_prev=M @ stages.T[:H], control_prev=M @ stages.Tu[:H],
                           observation=L[:, :, dx:dx + dy], slot_prev=L[:, :, dx + dy:],
                           common_gain=ric.Ehat[1:], private_gain=ric.F[1:, :, dx:],
                           slot_index=jnp.asarray(slot_idx), control_cost=ric.c0)


_recursion_jit = jax.jit(recursion_arrays)


@entry
@x64
def policy_recursion(problem: Problem, bits, info: Optional[InfoStructure] = None) -> PolicyRecursion:
    """The optimal strategy of schedule ``bits`` (k,) in recursive form (arrays on the host).

    O(H) memory: per time the CIB filter's gains and the control gains on the common
    estimate and on each agent's private innovations (:class:`PolicyRecursion`).

    Args:
        problem: a validated problem.
        bits: (k,) 0/1 schedule in the spec's option order.
        info: the compiled structure, if the caller has it.

    Returns:
        A :class:`PolicyRecursion` (NumPy arrays, shapes in its docstring).

    Example:
        >>> import jcco_jax
        >>> p = jcco_jax.load_problem("examples/paper_example.json")
        >>> rec = jcco_jax.policy_recursion(p, [1, 0, 0, 1])
        >>> rec.common_gain.shape[0], round(float(rec.control_cost), 3)
        (2, 45.947)
    """
    info = info or compile_structure(problem)
    bits = np.asarray(bits, np.float64)
    if bits.shape != (info.n_options,):
        raise ProblemError(f"bits: expected {info.n_options} entries, got shape {bits.shape}")
    sl = slot_index(info)
    rec = PolicyRecursion(*(np.asarray(a) for a in _recursion_jit(as_jax(problem.params), as_jax(info.layout),
                                                                   jnp.asarray(bits), jnp.asarray(sl))))
    # a slot already common at h has zero conditional variance, so its private gain is not
    # determined (the solver may leave a meaningless finite value there); it acts on a zero
    # innovation, and is set to 0 so that private_gain acts on private information only
    ct = info.common_time(bits)
    dy = sum(info.obs_dims)
    cy = np.concatenate([[0], np.cumsum(info.obs_dims)]).astype(int)
    F = rec.private_gain.copy()
    for h in range(1, info.horizon + 1):
        for c in np.flatnonzero(sl[h - 1] >= 0):
            t, off = divmod(int(sl[h - 1, c]), dy)
            j = int(np.searchsorted(cy, off, side="right"))
            when = ct[(j, t + 1)]
            if when is not None and when <= h:
                F[h - 1, :, c] = 0.0
    return rec._replace(private_gain=F)


def recursion_controls(rec: PolicyRecursion, Y):
    """Controls U (H, du) of the recursion on one observation path Y (H, dy) (pure, jittable).

    Each U_h uses only Y_1..Y_h (the recursion is causal); the filter is fed the controls
    it produced, as the agents' common filter is.
    """
    H, du, n_Z = rec.common_gain.shape
    dx = n_Z - rec.private_gain.shape[-1]
    flat = jnp.concatenate([jnp.ravel(Y), jnp.zeros((1,), Y.dtype)])     # index -1: padding -> 0

    def step(carry, xs):
        theta, u, s = carry
        Ap, Bp, Ly, Ls, Eh, Fp, idx, y = xs
        theta = Ap @ theta + Bp @ u + Ly @ y + Ls @ s
        s = flat[idx]
        u = Eh @ theta + Fp @ (s - theta[dx:])
        return (theta, u, s), u

    D_s = rec.private_gain.shape[-1]
    init = (jnp.zeros(n_Z, Y.dtype), jnp.zeros(du, Y.dtype), jnp.zeros(D_s, Y.dtype))
    xs = (rec.estimate_prev, rec.control_prev, rec.observation, rec.slot_prev, rec.common_gain, rec.private_gain,
          rec.slot_index, Y)
    return jax.lax.scan(step, init, xs)[1]


_controls_batch = jax.jit(jax.vmap(recursion_controls, in_axes=(None, 0)))


@x64
def batch_controls(rec: PolicyRecursion, Y) -> np.ndarray:
    """:func:`recursion_controls` of a batch of observation paths Y (m, H, dy): (m, H, du)."""
    return np.asarray(_controls_batch(PolicyRecursion(*(jnp.asarray(a) for a in rec)), jnp.asarray(Y, jnp.float64)))


@x64
def recursion_gains(rec: PolicyRecursion) -> np.ndarray:
    """The observation form (H du, H dy) of a recursion (dense: for small problems and tests),
    from the controls of the unit observation paths (the recursion is linear in Y)."""
    H, du = rec.common_gain.shape[:2]
    dy = rec.observation.shape[-1]
    U = batch_controls(rec, np.eye(H * dy).reshape(H * dy, H, dy))        # column c: Y = e_c
    return U.reshape(H * dy, H * du).T


def _sqrt_psd(S):
    w, V = jnp.linalg.eigh(S)
    return V * jnp.sqrt(jnp.clip(w, 0.0))[..., None, :]


def recursion_costs(params: Params, rec: PolicyRecursion, key, samples: int):
    """Total control cost of ``samples`` runs of the recursion on the true system: (samples,).

    Memory O(samples (H dy + n_Z)): the observation history is kept for the slot look-ups.
    """
    A, B, E = params.A, params.B, params.E
    H, dx = A.shape[0], A.shape[-1]
    dy = E.shape[1]
    du = B.shape[-1]
    n_Z = rec.common_gain.shape[-1]
    D_s = rec.private_gain.shape[-1]
    L1, L0, Lo = _sqrt_psd(params.Sigma_1), _sqrt_psd(params.Sigma_0), _sqrt_psd(params.Sigma_obs)

    def one(k):
        k1, k0, ko = jax.random.split(k, 3)
        x = L1 @ jax.random.normal(k1, (dx,))

        def step(carry, xs):
            x, theta, u, s, hist, cost = carry
            h, kh, A_h, B_h, E_h, Q1, Q2, L0_h, Lo_h, Ap, Bp, Ly, Ls, Eh, Fp, idx = xs
            ka, kb = jax.random.split(kh)
            y = E_h @ x + Lo_h @ jax.random.normal(kb, (dy,))
            hist = jax.lax.dynamic_update_slice(hist, y, (h * dy,))
            theta = Ap @ theta + Bp @ u + Ly @ y + Ls @ s
            s = hist[idx]
            u = Eh @ theta + Fp @ (s - theta[dx:])
            cost = cost + x @ Q1 @ x + u @ Q2 @ u
            x = A_h @ x + B_h @ u + L0_h @ jax.random.normal(ka, (dx,))
            return (x, theta, u, s, hist, cost), None

        init = (x, jnp.zeros(n_Z), jnp.zeros(du), jnp.zeros(D_s), jnp.zeros(H * dy + 1), jnp.zeros(()))
        xs = (jnp.arange(H), jax.random.split(jax.random.fold_in(k0, 1), H), A, B, E, params.Q1[:H], params.Q2,
              L0, Lo, rec.estimate_prev, rec.control_prev, rec.observation, rec.slot_prev, rec.common_gain,
              rec.private_gain, rec.slot_index)
        (xT, *_, cost), _ = jax.lax.scan(step, init, xs)
        return cost + xT @ params.Q1[H] @ xT

    return jax.vmap(one)(jax.random.split(key, samples))


_recursion_costs = jax.jit(recursion_costs, static_argnames=("samples",))


@x64
def recursion_monte_carlo(problem: Problem, rec: PolicyRecursion, *, samples: int = 20_000, seed: int = 0,
                          batch: int = 10_000):
    """Monte Carlo estimate (mean, standard error) of the recursion's control cost on the true system."""
    params = as_jax(problem.params)
    rec = PolicyRecursion(*(jnp.asarray(a) for a in rec))
    key = jax.random.PRNGKey(seed)
    out, done = [], 0
    while done < samples:
        key, sub = jax.random.split(key)
        out.append(np.asarray(_recursion_costs(params, rec, sub, samples=batch))[: samples - done])
        done += out[-1].shape[0]
    c = np.concatenate(out)
    return float(c.mean()), float(c.std(ddof=1) / np.sqrt(c.size))


# ----------------------------------------------------------------------------- sizes before allocating

#: Bytes per term of the spec's policy list: growth of the peak RSS of optimal_policy +
#: policy_terms + json.dumps per term, measured on CPython 3.12 (one-step delay, n = 2,
#: H = 100 and 200: 199 and 491 MB for 59,934 and 239,868 terms, so 1.62 kB per term; dict,
#: lists, float, JSON text, allocator slack); a d x e gain adds about 64 bytes per entry.
_TERM_BYTES = 1560
_ENTRY_BYTES = 64


def _term_counts(info: InfoStructure, bits=None):
    """(terms, gain entries) of the spec's ``policy`` list, counted in O(n H) without building
    it: exact for ``bits``; without, the largest over schedules (every observation that has a
    sharing option shared at its own time)."""
    H, n = info.horizon, info.agents
    dys = np.asarray(info.obs_dims, np.int64)
    dus = np.asarray(info.control_dims, np.int64)
    INF = H + 1
    C = np.array([[INF if r is None else r for r in row] for row in info.release], np.int64)   # (n, H)
    if bits is None:
        for (i, t) in info.choice_obs:
            C[i - 1, t - 1] = t
    else:
        for b, o in zip(np.asarray(bits), info.options):
            if b:
                C[o.agent - 1, o.label_time - 1] = min(C[o.agent - 1, o.label_time - 1], o.share_time)
    t = np.arange(1, H + 1)
    start = np.maximum(C, t[None, :])                                    # common to everyone from h = start
    hist = np.zeros((n, H + 2), np.int64)
    np.add.at(hist, (np.repeat(np.arange(n), H), np.minimum(start, INF).ravel()), 1)
    common_h = np.cumsum(hist.sum(axis=0))[1:H + 1]                      # #common observations at h
    common_el = np.cumsum((hist * dys[:, None]).sum(axis=0))[1:H + 1]
    # agent i's own observations still private at h: t <= h < start
    own = np.zeros((n, H + 2), np.int64)
    np.add.at(own, (np.repeat(np.arange(n), H), np.tile(t, n)), 1)
    np.add.at(own, (np.repeat(np.arange(n), H), np.minimum(start, INF).ravel()), -1)
    own_h = np.cumsum(own, axis=1)[:, 1:H + 1]                          # (n, H)
    useful = np.array([[info.action_common_time(j, s) is not None for j in range(1, n + 1)]
                       for s in range(1, H + 1)], bool)                 # (H, n): U_{j,s} common from s + 1
    act_h = np.concatenate([[0], np.cumsum(useful.sum(axis=1))])[:H]     # actions common at h
    act_el = np.concatenate([[0], np.cumsum((useful * dus[None, :]).sum(axis=1))])[:H]
    obs_terms = n * common_h + own_h.sum(axis=0)                         # per h, summed over agents
    terms = int(np.sum(2 * obs_terms + n * act_h))
    obs_el = common_el[None, :] + own_h * dys[:, None]                   # (n, H) observation elements
    entries = int(np.sum(dus[:, None] * (2 * obs_el + act_el[None, :])))
    return terms, entries


def dense_policy_bytes(info: InfoStructure, bits=None) -> int:
    """Estimated peak bytes of the dense forms (the spec's ``policy``) before allocating them.

    Counts the variable maps and the expanded-form scan (float64, host and device copies),
    the observation-form solve, the information masks, and the Python term list with its
    JSON text (``_TERM_BYTES`` per term, ``_ENTRY_BYTES`` per gain entry).  ``bits`` gives
    the exact term count of that schedule; without it, an upper bound.  Grows as H^2
    (n H times up to n H terms each).
    """
    H, n = info.horizon, info.agents
    dy, du = sum(info.obs_dims), sum(info.control_dims)
    N = H * (dy + du)
    maps = (H + 1) * (info.n_V + info.n_Z + du) * N * 8
    scan = (H + 1) * (info.n_Z + 2 * du) * N * 8          # Psi, the two einsums
    dense = (H * du) * N * 8 * 2 + (H * du) ** 2 * 8 * 3 + (H * du) * (H * dy) * 8
    masks = 2 * n * H * N
    terms, entries = _term_counts(info, bits)
    return int(2 * maps + 2 * scan + dense + masks + terms * _TERM_BYTES + entries * _ENTRY_BYTES)


def recursion_bytes(info: InfoStructure) -> int:
    """Estimated bytes of :func:`policy_recursion` (the filter and Riccati stage arrays it
    computes from, and the result): O(H n_V^2)."""
    H, n_Z, n_V = info.horizon, info.n_Z, info.n_V
    du, dy = sum(info.control_dims), sum(info.obs_dims)
    per_stage = 8 * (6 * n_V * n_V + 4 * n_V * n_Z + 6 * n_Z * n_Z + 4 * du * n_Z + n_Z * (dy + n_Z))
    return int((H + 1) * per_stage)


def dense_policy_fits(info: InfoStructure, bits=None) -> bool:
    """Whether the dense tables' estimate (:func:`dense_policy_bytes`) is within half the
    memory budget (:func:`jcco_jax.limits.memory_budget`)."""
    from .limits import memory_budget
    return dense_policy_bytes(info, bits) <= memory_budget() / 2


def require_dense_policy_fits(info: InfoStructure, bits=None) -> int:
    """Refuse (one-line :class:`ProblemError`) when the dense policy would not fit in half
    the memory budget; returns the estimate."""
    from .limits import fmt_bytes, require_memory
    est = dense_policy_bytes(info, bits)
    require_memory("policy: the dense policy tables (the answer's policy field)", 2 * est,
                   f"rerun with --no-policy (the recursive form, jcco_jax.policy_recursion, needs about "
                   f"{fmt_bytes(recursion_bytes(info))})")
    return est


# ----------------------------------------------------------------------------- state-space form


class ControllerGains(NamedTuple):
    """The optimal strategy as a linear time-varying controller, h = 1..H (index h - 1):

        xi_{h+1} = A[h] xi_h + B[h] y_h,      u_h = C[h] xi_h + D[h] y_h,      xi_1 = 0,

    with y_h the joint observation (dy,) at time h, agents in order, and u_h the joint
    control (du,).  The controller state xi_h = [Theta_{h-1}; s_{h-1}] holds the common
    estimate and the observations that may still be private after time h-1 (padded to a
    fixed size; padding stays zero).  Agent i's rows of C, D use only what agent i knows
    (the common estimate and its own private observations), so the joint controller is
    the decentralized optimum.  Shapes: A (H, m, m), B (H, m, dy), C (H, du, m), D (H, du, dy),
    m = the controller order; ``control_cost`` the optimal expected control cost c~_0.
    For time h: ``control.ss(A[h], B[h], C[h], D[h], dt)`` is the controller at that step.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    control_cost: float


def policy_gains(solution, bits=None) -> ControllerGains:
    """The optimal strategy of ``solution`` (a :class:`~jcco_jax.solve.Solution`), or of a
    Problem and its schedule ``bits``, as :class:`ControllerGains` (plain NumPy arrays).

    Args:
        solution: a Solution of :func:`jcco_jax.solve`, or a Problem (then ``bits`` is needed).
        bits: (k,) 0/1 schedule (default: the solution's own).

    Returns:
        :class:`ControllerGains`: per time h the linear controller xi_{h+1} = A[h] xi_h +
        B[h] y_h, u_h = C[h] xi_h + D[h] y_h (xi_1 = 0) and its control cost.

    Example:
        >>> import jcco_jax
        >>> sol = jcco_jax.solve(jcco_jax.load_problem("examples/paper_example.json"))
        >>> K = jcco_jax.policy_gains(sol)
        >>> K.D.shape[0], round(K.control_cost, 3)
        (2, 45.947)
    """
    if isinstance(solution, Problem):
        if bits is None:
            raise ProblemError("bits: a Problem needs its schedule's bits (or pass the Solution of jcco_jax.solve)")
        problem, info = solution, compile_structure(solution)
        rec = policy_recursion(problem, bits, info)
    elif hasattr(solution, "problem") and hasattr(solution, "bits"):
        problem, info = solution.problem, solution.info
        bits = solution.bits if bits is None else bits
        rec = solution.recursion if solution.recursion is not None and bits is solution.bits else None
        if rec is None:
            rec = policy_recursion(problem, bits, info)
    else:
        raise ProblemError(f"policy_gains: expected a Solution or a Problem, got {type(solution).__name__}")
    rec = PolicyRecursion(*(np.asarray(a) for a in rec))
    return _controller_state_space(rec, problem.state_dim, sum(problem.obs_dims))


def _controller_state_space(rec, dx: int, dy: int) -> ControllerGains:
    """The recursion of :class:`~jcco_jax.policy.PolicyRecursion` in state-space form.

    Theta_h = M_h Theta_{h-1} + Bu_h u_{h-1} + L_h y_h + Ls_h s_{h-1}; s_h = Ss_h s_{h-1} + Sy_h y_h
    (a selection: slot c of s_h is Y_h's component or one of s_{h-1}'s); u_h = K_h [Theta_h; s_h]
    with K_h = [E_h - F_h P, F_h], P selecting Theta's slot part.  With u_{h-1} = K_{h-1} xi_h
    the map xi_h -> xi_{h+1} = [Theta_h; s_h] is linear in (xi_h, y_h).
    """
    H, du, nZ = rec.common_gain.shape
    Ds = rec.private_gain.shape[-1]
    m = nZ + Ds
    P = np.zeros((Ds, nZ))
    P[:, dx:] = np.eye(Ds)
    K = np.concatenate([rec.common_gain - rec.private_gain @ P, rec.private_gain], axis=2)   # (H, du, m)
    A = np.zeros((H, m, m))
    Bm = np.zeros((H, m, dy))
    for h in range(H):
        # selection of s_h from (s_{h-1}, y_h): slot_index holds flat time-major observation indices
        idx = rec.slot_index[h]
        prev = {int(v): c for c, v in enumerate(rec.slot_index[h - 1]) if v >= 0} if h > 0 else {}
        Ss = np.zeros((Ds, Ds))
        Sy = np.zeros((Ds, dy))
        for c, v in enumerate(idx):
            if v < 0:
                continue
            t, off = divmod(int(v), dy)
            if t == h:
                Sy[c, off] = 1.0
            else:
                Ss[c, prev[int(v)]] = 1.0
        Kp = K[h - 1] if h > 0 else np.zeros((du, m))
        A[h, :nZ, :nZ] = rec.estimate_prev[h]
        A[h, :nZ, nZ:] = rec.slot_prev[h]
        A[h, :nZ] += rec.control_prev[h] @ Kp
        Bm[h, :nZ] = rec.observation[h]
        A[h, nZ:, nZ:] = Ss
        Bm[h, nZ:] = Sy
    C = K @ A
    D = K @ Bm
    return ControllerGains(A=A, B=Bm, C=C, D=D, control_cost=float(rec.control_cost))
