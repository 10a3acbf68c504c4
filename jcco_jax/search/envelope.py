"""Envelope geometry: Pareto steps, the lower hull of lines, and the certified parametric
search for J*(lambda) = min_S c(S) + lambda q(S) (docs/frontier.md).

J* is the minimum of one line per schedule, so it is concave and, every q(S) being >= 0,
non-decreasing.  Two consequences carry every certificate here:

* a line l with J*(a) >= l(a) - tol and J*(b) >= l(b) - tol (proven lower bounds at both
  ends) is J* on [a, b] within tol: J* >= the chord of its end values (concavity) and
  J* <= l (l is one of its lines);
* a line of slope q = 0 proven at a: J* = l on [a, inf) (J* is non-decreasing and <= l).

The search of Eisner and Severance asks an oracle for an optimal line at the breakpoint of
two lines; with an exact oracle it finds the p pieces in 2p - 1 calls.  With a bounding
oracle (the bounded search) each call returns its best line and a proven lower bound on J*
at its lambda: a breakpoint is certified where that bound meets the two lines' value there,
and a piece is proven where both its ends are.  A deadline leaves the breakpoints not yet
asked unproven (their bound -inf), never silently closed.

The frontier's step functions live here too: c_e = min { c(S) : el(S) <= e } is "at most"
(non-increasing in e), the min-plus convolution of such functions is one again
(:func:`min_plus_convolve`, for parts that share no state), and Lagrangian lines
L(mu) <= min_S c(S) + mu el(S) bound it from below by weak duality (:func:`dual_bounds`).

Pure NumPy on floats (no JAX); tolerances from :mod:`jcco_jax.certificate`.
"""

from __future__ import annotations

import math
from typing import Callable, Iterable, List, NamedTuple, Sequence, Tuple

import numpy as np

from .. import certificate as cert

__all__ = ["Line", "Piece", "pareto_points", "hull_envelope", "certified_envelope", "piece_proven",
           "min_plus_convolve", "dual_bounds"]


class Line(NamedTuple):
    """One schedule's line c + lambda q: control ``control``, slope ``comm`` (>= 0), bits
    (k,); ``lower``: a proven lower bound on J* at ``lam`` (the price it was found at)."""

    control: float
    comm: float
    bits: np.ndarray
    lower: float
    lam: float

    def at(self, lam: float) -> float:
        return self.control if self.comm == 0 else self.control + lam * self.comm


class Piece(NamedTuple):
    """``line`` is the envelope on [lo, hi] (hi = inf for the last piece); lower_lo and
    lower_hi: proven lower bounds on J* at lo and at hi (for the last piece: on J*'s limit),
    -inf where unknown."""

    line: Line
    lo: float
    hi: float
    lower_lo: float
    lower_hi: float


def piece_proven(p: Piece) -> bool:
    """Whether the piece is J* over its whole range: proven at both ends (docstring above);
    the last piece (slope 0) needs only its left end."""
    left = cert.proven(p.lower_lo, p.line.at(p.lo))
    if math.isinf(p.hi):
        return left and p.line.comm == 0
    return left and cert.proven(p.lower_hi, p.line.at(p.hi))


def pareto_points(elements, control, rtol: float = cert.TIE_RTOL) -> np.ndarray:
    """Indices of the Pareto set of points (elements, control): ascending elements and
    strictly decreasing control (a point counts only if it beats the previous one by more
    than rtol of their magnitude); ties broken by the first index."""
    elements, control = np.asarray(elements), np.asarray(control)
    order = np.lexsort((np.arange(len(control)), control, elements))
    # only the first (least control) of each element count can be kept: one look per count
    first = np.ones(len(order), dtype=bool)
    first[1:] = elements[order][1:] != elements[order][:-1]
    keep, best = [], np.inf
    for j in order[first]:
        if control[j] < best - cert.tie_tolerance(best, control[j], rtol=rtol):
            keep.append(int(j))
            best = control[j]
    return np.asarray(keep, dtype=np.int64)


def hull_envelope(lines: Sequence[Line]) -> List[Piece]:
    """J*(lambda) from lines that contain every envelope line (exact lines, e.g. the Pareto
    points when every element costs the same): the lower convex hull of the points
    (comm, control), slopes descending.  Each piece's lower bounds are its own exact values."""
    ctl = cert.magnitude(*(l.control for l in lines))
    com = cert.magnitude(*(l.comm for l in lines))
    L = sorted(lines, key=lambda l: (-l.comm, l.control))
    hull: List[Line] = []
    for l in L:
        if hull and abs(hull[-1].comm - l.comm) <= cert.TIE_RTOL * com:
            continue                                  # same slope: the first (least control) stays
        while hull and l.control <= hull[-1].control + cert.TIE_RTOL * ctl:
            hull.pop()                                # dominated for every lambda >= 0
        while len(hull) >= 2:
            a, b = hull[-2], hull[-1]
            # b is optimal somewhere iff its breakpoint with a comes before its breakpoint with l
            lab = (b.control - a.control) / (a.comm - b.comm)
            lbl = (l.control - b.control) / (b.comm - l.comm)
            if lbl <= lab + cert.tie_tolerance(lab, lbl):
                hull.pop()
            else:
                break
        hull.append(l)
    pieces, lo = [], 0.0
    for j, l in enumerate(hull):
        hi = math.inf if j + 1 == len(hull) else (hull[j + 1].control - l.control) / (l.comm - hull[j + 1].comm)
        if hi > lo:
            pieces.append(Piece(l, lo, hi, l.at(lo), l.at(hi) if math.isfinite(hi) else l.control))
            lo = hi
    return pieces


def certified_envelope(oracle: Callable[[float], Line], right: Line, expired: Callable[[], bool] = lambda: False
                       ) -> tuple:
    """The lower envelope of every schedule's line by the parametric search, each piece with
    proven lower bounds at its ends (module docstring).

    oracle(lam) returns the best line it finds at lam, its ``lower`` a proven lower bound on
    J*(lam); ``right``: the least-control line of slope 0 (the envelope for large lambda),
    with a proven lower bound on that least control.  ``expired()`` says when to stop asking:
    the breakpoints not asked then are left unproven.  Returns (pieces in ascending lambda,
    oracle calls).
    """
    calls = [0]

    def call(lam):
        calls[0] += 1
        return oracle(lam)

    left = call(0.0)
    scale = cert.magnitude(left.control, right.control)
    if left.comm == 0 or left.control >= right.control - cert.TIE_RTOL * scale:
        # one line is optimal everywhere: right, or left where it too has slope 0 and less control
        best = left if left.comm == 0 and left.control < right.control else right
        return [Piece(best, 0.0, math.inf, left.lower, max(left.lower, right.lower))], calls[0]
    out: List[tuple] = []        # (line, its right breakpoint, the bound on J* there), ascending lambda
    stack = [(left, right)]
    while stack:
        a, b = stack.pop()
        lam = (b.control - a.control) / (a.comm - b.comm)
        if lam <= 0.0:                      # b is below a at every lambda >= 0: a has no piece
            out.append((a, 0.0, left.lower))
            continue
        if expired():
            out.append((a, lam, -math.inf))
            continue
        l = call(lam)
        if l.at(lam) < a.at(lam) - cert.TIE_RTOL * scale and b.comm < l.comm < a.comm:
            stack.append((l, b))            # popped after (a, l): ascending order of output
            stack.append((a, l))
            continue
        out.append((a, lam, l.lower))       # proven where l.lower meets a(lam) = b(lam)
    out.append((right, math.inf, right.lower))
    pieces, lo, lower_lo = [], 0.0, left.lower
    for line, hi, lower_hi in out:
        if hi > lo or math.isinf(hi):
            if math.isinf(hi):
                lower_hi = max(lower_hi, lower_lo)           # J* is non-decreasing
            pieces.append(Piece(line, lo, hi, lower_lo, lower_hi))
            lo, lower_lo = hi, lower_hi
        else:                               # no width: both bounds hold at the same lambda
            lower_lo = max(lower_lo, lower_hi)
    return pieces, calls[0]


def min_plus_convolve(parts: Sequence[np.ndarray], E: int) -> Tuple[np.ndarray, List[np.ndarray]]:
    """F(e) = min over e_1 + ... + e_C <= e of sum_c F_c(e_c), e = 0..E, of "at most"
    functions F_c (part c: F_c[x], x = 0..len - 1); F is "at most" too (its last value
    repeated past the parts' total).  Returns (F (E+1,), args): args[c][e] the x part c
    spends where parts 0..c spend at most e in all, to split a total back from the last part."""
    G = np.zeros(1)
    args = []
    for W in parts:
        E_c = len(W) - 1
        n_new = min(E, len(G) - 1 + E_c) + 1
        cand = np.full((n_new, E_c + 1), np.inf)
        for x in range(E_c + 1):
            e = np.arange(x, n_new)
            cand[x:, x] = G[np.minimum(e - x, len(G) - 1)] + W[x]
        arg = np.argmin(cand, axis=1)
        G = cand[np.arange(n_new), arg]
        args.append(arg)
    G = np.concatenate([G, np.full(E + 1 - len(G), G[-1])]) if len(G) < E + 1 else G[:E + 1]
    return G, args


def dual_bounds(duals: Iterable[Tuple[float, float]], E: int, floor: float, first: float) -> np.ndarray:
    """Lower bounds (E+1,) on an "at most" frontier c_e, e = 0..E: from each Lagrangian line
    (mu, L) with L <= min_S c(S) + mu el(S), c_e >= L - mu e (weak duality); c_e >= ``floor``
    (c_E, e.g. the full-sharing control) everywhere; c_0 >= ``first`` (known exactly); and
    c_e >= c_e' for e' > e (non-increasing)."""
    e = np.arange(E + 1)
    lb = np.full(E + 1, floor, dtype=np.float64)
    for mu, L in duals:
        lb = np.maximum(lb, L - mu * e)
    lb[0] = max(lb[0], first)
    return np.maximum.accumulate(lb[::-1])[::-1]
