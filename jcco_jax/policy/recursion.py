"""The recursive form of the optimal strategy (:func:`policy_recursion`).

Per time the CIB filter's gains, which update the common estimate Theta_h = E[Z_h | C_h],
and the control gains on Theta_h and on each agent's private innovation.  O(H) memory (for
a bounded number of possibly private observations per time), where both dense forms grow as
H^2.  :func:`recursion_arrays` is jitted/pure; :func:`policy_recursion` adds the bookkeeping.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..programs import entry, older_emitters_jit
from .._numerics import RTOL, block_offsets, x64
from ..errors import ProblemError
from ..core.filter import cib_filter, stage_arrays
from ..problem import Params, Problem
from ..core.riccati import riccati
from ..structure import InfoStructure, Layout, schedule_mask
from ..prepared import prepared
from ..types import Arr, Float, Int

__all__ = ['PolicyRecursion', 'slot_index', 'recursion_arrays', 'policy_recursion', 'recursion_controls', 'batch_controls', 'recursion_gains']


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
    cy = block_offsets(info.obs_dims)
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


_recursion_jit = older_emitters_jit(recursion_arrays)    # one run per solve: compiled for a fast compile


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
    c = prepared(problem, check=False, info=info)
    problem, info = c.problem, c.info
    bits = np.asarray(bits, np.float64)
    if bits.shape != (info.n_options,):
        raise ProblemError(f"bits: expected {info.n_options} entries, got shape {bits.shape}")
    sl = slot_index(info)
    rec = PolicyRecursion(*(np.asarray(a) for a in _recursion_jit(c.params, c.layout,
                                                                   jnp.asarray(bits), jnp.asarray(sl))))
    # a slot already common at h has zero conditional variance, so its private gain is not
    # determined (the solver may leave a meaningless finite value there); it acts on a zero
    # innovation, and is set to 0 so that private_gain acts on private information only
    ct = info.common_time(bits)
    dy = sum(info.obs_dims)
    cy = block_offsets(info.obs_dims)
    F = rec.private_gain.copy()
    for h in range(1, info.horizon + 1):
        for c in np.flatnonzero(sl[h - 1] >= 0):
            t, off = divmod(int(sl[h - 1, c]), dy)
            j = int(np.searchsorted(cy, off, side="right"))
            when = ct[(j, t + 1)]
            if when is not None and when <= h:
                F[h - 1, :, c] = 0.0
    return rec._replace(private_gain=F)


class RecursionStage(NamedTuple):
    """The recursion's arrays at one stage h (leading axis H when stacked; see
    :class:`PolicyRecursion`): estimate_prev (n_Z, n_Z), control_prev (n_Z, du),
    observation (n_Z, dy), slot_prev (n_Z, D_s), common_gain (du, n_Z), private_gain
    (du, D_s), slot_index (D_s,) int."""

    estimate_prev: Float[Arr, "nZ nZ"]
    control_prev: Float[Arr, "nZ du"]
    observation: Float[Arr, "nZ dy"]
    slot_prev: Float[Arr, "nZ Ds"]
    common_gain: Float[Arr, "du nZ"]
    private_gain: Float[Arr, "du Ds"]
    slot_index: Int[Arr, "Ds"]


def recursion_stages(rec: PolicyRecursion) -> RecursionStage:
    """The per-stage arrays of a recursion (stacked over H), for a ``lax.scan``."""
    return RecursionStage(estimate_prev=rec.estimate_prev, control_prev=rec.control_prev, observation=rec.observation,
                          slot_prev=rec.slot_prev, common_gain=rec.common_gain, private_gain=rec.private_gain,
                          slot_index=rec.slot_index)


def recursion_step(st: RecursionStage, theta, u, s, y, observed, dx: int):
    """One step of the recursion: the common estimate theta_h (n_Z,) from theta_{h-1}, the
    last controls u (du,), the last slot values s (D_s,) and Y_h = ``y`` (dy,); the slot
    values s_h read from ``observed`` (every observation so far, time-major, index -1 the
    padding 0); the controls u_h.  Returns (theta_h, u_h, s_h)."""
    theta = st.estimate_prev @ theta + st.control_prev @ u + st.observation @ y + st.slot_prev @ s
    s = observed[st.slot_index]
    u = st.common_gain @ theta + st.private_gain @ (s - theta[dx:])
    return theta, u, s


class _ControlStage(NamedTuple):
    """One stage of the scan of :func:`recursion_controls`: the recursion's arrays at h and
    the observation Y_h (dy,)."""

    rec: RecursionStage
    y: Float[Arr, "dy"]


def recursion_controls(rec: PolicyRecursion, Y):
    """Controls U (H, du) of the recursion on one observation path Y (H, dy) (pure, jittable).

    Each U_h uses only Y_1..Y_h (the recursion is causal); the filter is fed the controls
    it produced, as the agents' common filter is.
    """
    H, du, n_Z = rec.common_gain.shape
    dx = n_Z - rec.private_gain.shape[-1]
    flat = jnp.concatenate([jnp.ravel(Y), jnp.zeros((1,), Y.dtype)])     # index -1: padding -> 0

    def step(carry, st: _ControlStage):
        theta, u, s = recursion_step(st.rec, *carry, st.y, flat, dx)
        return (theta, u, s), u

    D_s = rec.private_gain.shape[-1]
    init = (jnp.zeros(n_Z, Y.dtype), jnp.zeros(du, Y.dtype), jnp.zeros(D_s, Y.dtype))
    return jax.lax.scan(step, init, _ControlStage(recursion_stages(rec), Y))[1]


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
