"""The structured perspective bound from its dual side: a bound whose evaluation costs
O(n), not O(du n) (docs/bounded.md, "The latent dual").

With the structured form (:mod:`.lowrank`) a node's conditioned covariance is
Sigma~ = Gn Gn' + diag(dn) (Gn (n, r): the state's latent factor, r <= d_x), so for
M = K + W in the sharing pattern

    q(M) = tr(M' Lambda~ M Sigma~) = ||Lambda~^{1/2} M Gn||^2 + sum_c dn_c m_c' Lambda~ m_c,

m_c the column of M at component c.  The only coupling between columns is V = M Gn
(du, r).  By Fenchel-Young, ||Lambda~^{1/2} V||^2 >= 2 <Gamma, V> - tr(Gamma' Lambda~^{-1}
Gamma) for every Gamma (du, r), and what is left separates by column: with g_c = Gamma Gn_c,

    min over m_c in a row set R of  dn_c m_c' Lambda~ m_c + 2 g_c' m_c = -g_R' (Lambda~_RR)^{-1} g_R / dn_c,

R the owner's rows (A_c: unshared) or every row (B_c: shared).  So for every Gamma

    dual(Gamma) = 2 <Gamma, K Gn> - tr(Gamma' Lambda~^{-1} Gamma) + sum_{c outside the free slots} A_c
                  + sum_{b free} min(A_b, lambda_b + B_b)
                <= min over T in F of f~(I + T) + lambda(T),

a proven bound of the *integer* problem at any Gamma (weak duality; no convergence needed).
Its maximum is the perspective relaxation's minimum (the convex hull of each slot's two
cases is its perspective term), so it is the same bound as :mod:`.perspective`'s, reached
through du r variables instead of du n, and each evaluation costs O(du r^2 + n b (b + r)).
Fixing s_b = 1 puts lambda_b + B_b in place of the minimum: the schedules that share b are
bounded by dual(Gamma) + max(0, lambda_b + B_b - A_b) (the children's bounds).

It is maximised by L-BFGS (optax) on a smoothed dual (each min replaced by a soft minimum,
which is below it, with the smoothing shrunk in levels); the bound is the exact dual at the
best iterate.  Shapes: n = n_Z, du controls, r latent columns, m slots, bo the most own
rows of a column.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._numerics import psd_solve
from ..programs import older_emitters_jit
from .lowrank import conditioned_factor, lam_apply, lam_inv_apply, q2_block, shared_components
from ..types import Arr, Float, Int

__all__ = ["latent_bounds", "LEVELS"]

_TINY = float(np.finfo(np.float64).tiny)
#: The smoothing levels, relative to the node's scale: each min(a, b) is replaced by
#: min(a, b) - mu log(1 + exp(-|a - b| / mu)) <= min(a, b), mu = level x scale.
LEVELS = (1e-3, 1e-4, 1e-5, 1e-6, 1e-8)
_MEMORY = 10
#: A level ends once a step lowers the smoothed objective (in units of the node's scale) by
#: at most this (the line search found nothing better).
STALL = 1e-13
#: Stalled steps in a row that end a level (each restarts the curvature memory first).
STALLS = 2
#: The iterations end once the upper bound on P and the bound are within this share of the
#: node's scale.
MEET = 1e-9


class _Latent(NamedTuple):
    """One node's dual, the arrays its evaluations read.

    Gn (n, r), idn (n,) 1 / dn (0 where a column is known), KG (du, r) = K Gn;
    Lambda~^{-1} in Woodbury form: q_idx, qi_val (du, b), V (du, r), CL (r, r);
    rows (n, bo) each column's own rows (padding 0), Loi (n, bo, bo) (Lambda~_oo)^{-1} on
    them (0 on padding); col_slot (n,) (m: no slot), price, free (m,); ok: the bound
    applies (no known column carries latent weight); scale = tr(KG' Lambda~ KG) (>= f~(I):
    the cost of using no observation), the unit of the smoothing levels."""

    Gn: Float[Arr, "n r"]
    idn: Float[Arr, "n"]
    KG: Float[Arr, "du r"]
    q_idx: Int[Arr, "du b"]
    q_val: Float[Arr, "du b"]
    qi_val: Float[Arr, "du b"]
    U: Float[Arr, "du r"]
    V: Float[Arr, "du r"]
    CL: Float[Arr, "r r"]
    rows: Int[Arr, "n bo"]
    Loi: Float[Arr, "n bo bo"]
    col_slot: Int[Arr, "n"]
    price: Float[Arr, "m"]
    free: Float[Arr, "m"]
    ok: Float[Arr, ""]
    scale: Float[Arr, ""]

    def lam(self, Y):
        """Lambda~ Y for Y (du, k)."""
        return lam_apply(self.q_idx, self.q_val, self.U, Y)

    def lam_inv(self, Y):
        """Lambda~^{-1} Y for Y (du, k) (Woodbury)."""
        return lam_inv_apply(self.q_idx, self.qi_val, self.V, self.CL, Y)


def _parts(data, h, shared, free, price) -> _Latent:
    """The node's :class:`_Latent` at stage h: shared, free, price (m,) as in
    :func:`.perspective.perspective_bounds` (``data`` a PerspectiveData with ``lowrank``)."""
    lr = data.lowrank
    Gn, dn = conditioned_factor(lr.F[h], lr.d[h], shared_components(data.col_slot[h], shared))
    rows, on = lr.col_rows[h], lr.col_on[h]
    q_idx, q_val, U = lr.q_idx[h], lr.q_val[h], lr.U[h]
    Qab = q2_block(q_idx, q_val, rows)
    m2 = on[:, :, None] * on[:, None, :]
    eye = jnp.eye(rows.shape[1], dtype=Gn.dtype)
    Loo = (Qab + jnp.einsum("car,cbr->cab", U[rows], U[rows])) * m2 + eye * (1.0 - on)[:, None, :]
    Loi = jax.vmap(lambda M: psd_solve(M, eye, unroll=True))(Loo) * m2
    live = dn > 0
    idn = jnp.where(live, 1.0 / jnp.where(live, dn, 1.0), 0.0)
    cs = data.col_slot[h]
    slot_free = jnp.concatenate([free, jnp.zeros(1, free.dtype)])[cs] > 0
    weight = jnp.sum(Gn * Gn, axis=1) > 0
    ok = ~jnp.any(~live & weight & (slot_free | (jnp.sum(on, axis=1) > 0)))
    K = data.K[h]
    KG = K @ Gn[:K.shape[1]]
    lt = _Latent(scale=jnp.zeros((), Gn.dtype), Gn=Gn, idn=idn, KG=KG, q_idx=q_idx, q_val=q_val, qi_val=lr.qi_val[h], U=U,
                 V=lr.V[h], CL=lr.CL[h], rows=rows, Loi=Loi, col_slot=cs, price=price, free=free,
                 ok=ok.astype(Gn.dtype))
    return lt._replace(scale=jnp.sum(KG * lt.lam(KG)))


class _Columns(NamedTuple):
    """The dual's pieces at a Gamma (:func:`_columns`)."""

    G1: Float[Arr, "du r"]            # Gamma' = Lambda~ Y
    Y: Float[Arr, "du r"]             # Lambda~^{-1} Gamma as computed
    Cg: Float[Arr, "r r"]             # Y' Gamma'
    go: Float[Arr, "n bo"]            # the owners' g_o
    A: Float[Arr, "n"]                # the columns' unshared minima
    B: Float[Arr, "n"]                # their shared minima


def _columns(lt: _Latent, Gam) -> _Columns:
    """The pieces of the dual at Gam' = Lambda~ Y, Y = Lambda~^{-1} Gam as computed (Gam' =
    Gam but for rounding): (Gam' (du, r), Y, Cg = Gam'' Lambda~^{-1} Gam' = Y' Gam' (r, r),
    go (n, bo) the owners' g_o, A (n,), B (n,) the columns' unshared and shared minima).
    At Gam' every term is a product by Lambda~, no inverse (g_c' Lambda~^{-1} g_c =
    (Y Gn_c)' Lambda~ (Y Gn_c)), so the value is the dual at a point, a bound, to the rounding
    of products.  With the inverse itself the Woodbury form's cancellation (about eps
    cond(Lambda~) of the cost, 1e-10 at cond 5e5) entered the value, and the best of the
    iterates picked it up: bounds 2e-10 above the enumerated minimum (a review's finding)."""
    Y = lt.lam_inv(Gam)
    G1 = lt.lam(Y)
    Cg = Y.T @ G1
    B = -jnp.sum((lt.Gn @ Cg) * lt.Gn, axis=1) * lt.idn
    go = jnp.einsum("cor,cr->co", G1[lt.rows], lt.Gn)
    A = -jnp.einsum("co,cop,cp->c", go, lt.Loi, go) * lt.idn
    return _Columns(G1=G1, Y=Y, Cg=Cg, go=go, A=A, B=B)


def _slots(lt: _Latent, A, B):
    """(Ab (m + 1,) per slot the unshared minima, the last: components of no slot; Bb (m,) the
    shared minima plus the price)."""
    m = lt.price.shape[0]
    Ab = jax.ops.segment_sum(A, lt.col_slot, num_segments=m + 1)
    Bb = jax.ops.segment_sum(B, lt.col_slot, num_segments=m + 1)[:m] + lt.price
    return Ab, Bb


def _dual(lt: _Latent, Gam, mu):
    """(the dual at Gam (du, r) with each slot's min smoothed by mu >= 0 (mu = 0: exact),
    per slot the increment max(0, lambda_b + B_b - A_b) of the bound with b shared (m,))."""
    c = _columns(lt, Gam)
    first = 2.0 * jnp.sum(c.G1 * lt.KG) - jnp.trace(c.Cg)
    Ab, Bb = _slots(lt, c.A, c.B)
    m = Bb.shape[0]
    fr = lt.free > 0
    gap = Ab[:m] - Bb
    soft = jnp.minimum(Ab[:m], Bb) - mu * jnp.log1p(jnp.exp(-jnp.abs(gap) / jnp.maximum(mu, _TINY)))
    blocks = jnp.where(fr, jnp.where(mu > 0, soft, jnp.minimum(Ab[:m], Bb)), Ab[:m])
    return first + jnp.sum(blocks) + Ab[m], jnp.where(fr, jnp.maximum(0.0, -gap), 0.0)


def _primal(lt: _Latent, Gam, mu):
    """An upper bound on the relaxation's minimum P: its objective at the point Gam (du, r)
    gives, each free slot shared with the soft minimum's weight s_b (0 or 1 at mu = 0) and
    each column at its case's minimiser, w0_c (own rows) and w1_c (every row) mixed as
    (1 - s_b) w0_c + s_b w1_c, whose perspective term is at most (1 - s_b) c0 + s_b c1 (a
    convex hull).  Used only to stop once the two sides meet, never as a bound."""
    c = _columns(lt, Gam)
    LiG, go, A, B = c.Y, c.go, c.A, c.B
    Ab, Bb = _slots(lt, A, B)
    m = Bb.shape[0]
    gap = (Bb - Ab[:m]) / jnp.maximum(mu, _TINY)
    s_b = jnp.where(lt.free > 0, jnp.where(mu > 0, jax.nn.sigmoid(-gap), (gap < 0).astype(A.dtype)), 0.0)
    s_c = jnp.concatenate([s_b, jnp.zeros(1, s_b.dtype)])[lt.col_slot]              # (n,)
    w0 = -jnp.einsum("cop,cp->co", lt.Loi, go) * lt.idn[:, None]                     # (n, bo) on the owners' rows
    V = lt.KG - LiG @ (lt.Gn.T @ ((s_c * lt.idn)[:, None] * lt.Gn))                  # the shared parts, rank r
    V = V + jax.ops.segment_sum(((1.0 - s_c)[:, None] * w0).reshape(-1)[:, None]
                                * jnp.repeat(lt.Gn, lt.rows.shape[1], axis=0), lt.rows.reshape(-1),
                                num_segments=V.shape[0])
    noise = jnp.sum((1.0 - s_c) * -A + s_c * -B)                                    # c0 = -A_c, c1 = -B_c
    return jnp.vdot(V, lt.lam(V)) + noise + jnp.sum(s_b * lt.price)


class _State(NamedTuple):
    """The L-BFGS loop's state: the iterate Gamma / scale, optax's state, the steps run, the
    smoothing level and the steps run in it, the best exact dual so far, the best per-slot
    bounds (m,), the least upper bound on P seen (:func:`_primal`) and the steps in a row
    that did not lower the smoothed objective (two end a level)."""

    Gam: Float[Arr, "du r"]
    opt: object
    k: Int[Arr, ""]
    level: Int[Arr, ""]
    in_level: Int[Arr, ""]
    best: Float[Arr, ""]
    inb: Float[Arr, "m"]
    primal: Float[Arr, ""]
    stalls: Int[Arr, ""]


def _one(data, h, shared, free, price, target, Gam0, iterations: int):
    """(bound, the last Gamma, inb (m,)) for one node; see :func:`latent_bounds`.  One loop
    over the steps of every level (the level a value, not a Python loop: one L-BFGS step
    traced, a fifth of the program to compile)."""
    lt = _parts(data, h, shared, free, price)
    scale = jnp.maximum(lt.scale, _TINY)
    per_level = max(1, iterations // len(LEVELS))
    levels = jnp.asarray(LEVELS, lt.Gn.dtype)
    solver = optax.lbfgs(memory_size=_MEMORY)          # zoom line search (backtracking: weaker, slower)

    def exact(Gam):
        v, inc = _dual(lt, Gam, 0.0)
        ok = jnp.isfinite(v)
        return jnp.where(ok, v, -jnp.inf), jnp.where((lt.free > 0) & ok, v + inc, -jnp.inf)

    v0, inb0 = exact(Gam0)
    z0, inbz = exact(jnp.zeros_like(Gam0))
    # the iterates are Gamma / scale and the objective the dual / scale: the same numbers in
    # every cost unit (Gamma and the dual scale with the costs); a start that is not finite
    # (a parent's diverged iterate) is not taken (0 x NaN would be NaN: every iterate and
    # every child's start after it; a review's finding)
    use = (v0 >= z0) & jnp.all(jnp.isfinite(Gam0))
    X = jnp.where(use, Gam0, 0.0) / scale
    zero = jnp.zeros((), jnp.int32)
    state = _State(Gam=X, opt=solver.init(X), k=zero, level=zero, in_level=zero, best=jnp.maximum(v0, z0),
                   inb=jnp.maximum(inb0, inbz), primal=jnp.asarray(jnp.inf, X.dtype), stalls=zero)

    def step(s: _State) -> _State:
        mu = levels[s.level] * scale
        f = lambda X: -_dual(lt, scale * X, mu)[0] / scale  # noqa: E731
        value, grad = optax.value_and_grad_from_state(f)(s.Gam, state=s.opt)
        upd, opt = solver.update(grad, s.opt, s.Gam, value=value, grad=grad, value_fn=f)
        X = optax.apply_updates(s.Gam, upd)
        v, inb = exact(scale * X)
        up = _primal(lt, scale * X, mu)
        stalled = value - optax.tree_utils.tree_get(opt, "value") <= STALL
        stalls = jnp.where(stalled, s.stalls + 1, 0)
        # a level ends after its steps or two stalled steps in a row; a stalled step or a new
        # level restarts the curvature memory (the smoothed function changed)
        done = (s.in_level + 1 >= per_level) | (stalls >= STALLS)
        opt = jax.tree.map(lambda a, b: jnp.where(stalled | done, a, b), solver.init(X), opt)
        return _State(Gam=X, opt=opt, k=s.k + 1, level=s.level + done, in_level=jnp.where(done, 0, s.in_level + 1),
                      best=jnp.maximum(s.best, v), inb=jnp.maximum(s.inb, inb),
                      primal=jnp.minimum(s.primal, jnp.where(jnp.isfinite(up), up, jnp.inf)),
                      stalls=jnp.where(done, 0, stalls))

    def go(s: _State):
        # until the bound reaches the target (pruned), the two sides meet, or the last level
        # ends; not at a floor: a node that cannot be pruned still gives its children their
        # bounds with one slot shared, and those need the optimum (at one-step delay n = 1000
        # stopping there took 30 nodes to 83)
        return (s.level < len(LEVELS)) & (s.best < target) & (s.primal - s.best > MEET * scale)

    state = jax.lax.while_loop(go, step, state)
    ok = lt.ok > 0
    return (jnp.where(ok, state.best, -jnp.inf), scale * state.Gam, jnp.where(ok, state.inb, -jnp.inf))


def latent_bounds(data, h: Int[Arr, "B"], shared: Float[Arr, "B m"], free: Float[Arr, "B m"],
                  price: Float[Arr, "B m"], target: Float[Arr, "B"], Gam_start: Float[Arr, "B du r"],
                  iterations: int = 600):
    """Certified lower bounds of min_{T in F} f~_h(I + T) + lambda(T) for a batch, as
    :func:`.perspective.perspective_bounds` (``data.lowrank`` not None): h (B,), shared,
    free, price (B, m), target (B,) (stop once a bound reaches it; +inf: to convergence, that
    is until an upper bound on the relaxation's minimum meets it), Gam_start (B, du, r) warm
    starts (any values give valid bounds; zeros: none).  Pure and jittable (vmapped).
    Returns (bounds (B,), -inf where the bound does not apply; the last Gammas (B, du, r);
    inb (B, m), per free slot a bound on the schedules that share it, -inf elsewhere)."""
    return jax.vmap(lambda hh, s, f, p, t, G0: _one(data, hh, s, f, p, t, G0, iterations))(
        h, shared, free, price, target, Gam_start)


latent_bounds_jit = older_emitters_jit(latent_bounds, static_argnames=("iterations",))    # programs.OLDER_EMITTERS
