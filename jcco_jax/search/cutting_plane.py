"""The window dual's cutting-plane model and its trust-region step (docs/bounded.md, "The
bundle step"; used by :func:`.lagrangian.ascend`).

Each stage term of the window dual, g_h(lambda_h) = min over T of f_h(T + G_h) +
lambda_h(T), is concave and piecewise linear in the split: every stage minimiser seen, with
its value f_h, is a *cut* g_h(lambda) <= f_h(T) + lambda_h(T), exact where T is a minimiser.
The model m(lambda) = const + sum_h (the least of stage h's cuts) lies above L everywhere.
The step maximises m over the split's constraints within a box around the best split found
(a linear program, scipy's HiGHS) and proposes that split; the ascent computes L there with
the stage searches, and keeps the box's radius by how much of the model's predicted rise L
made.  Where the model's maximum over every split is within a tolerance of the best L, no
split beats the best by more than it (m lies above L): the ascent on this support has
converged.

The model only proposes splits; no bound is ever read from it.  Host-side (numpy, scipy):
nothing here is traced.  A column is a stage's slot mask (free slots included: a slot off
the support is shared free, so it is in every column of its stage, and a column stays a cut
when the support grows).
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence

import numpy as np
from scipy.optimize import linprog
from scipy.sparse import coo_matrix

__all__ = ["Planes", "RADIUS", "SHRINK", "GROWTH", "CONVERGED"]

#: The first box's radius, as a fraction of each observation's price.
RADIUS = 0.1
#: A step that lowers L shrinks the box by this factor.
SHRINK = 0.7
#: A step that makes at least this fraction of the model's predicted rise doubles the box
#: (up to the whole price).
GROWTH = 0.7
#: The ascent on a support has converged once the model's maximum over every split (an upper
#: bound on L's there) is less than this fraction of the gap to the best schedule's cost above
#: the best L.
CONVERGED = 0.01


class Planes:
    """The cutting-plane model of L: per stage, {slot mask: f_h} of the stage minimisers seen,
    over the windows' supports (:meth:`widen` takes new supports; the cuts stay)."""

    def __init__(self, windows, H: int, const: float):
        self.H, self.const = H, const
        self.cols: List[Dict[int, float]] = [dict() for _ in range(H)]
        self.widen(windows)

    def widen(self, windows) -> None:
        """Take the windows' (possibly grown) supports: one LP variable per supported stage
        of each window."""
        self.windows = list(windows)
        self.var: Dict[tuple, int] = {}
        self.at: List[Dict[int, int]] = [dict() for _ in range(self.H)]   # stage h: slot bit -> variable
        for j, w in enumerate(self.windows):
            for r, (h, b) in enumerate(zip(w.stages, w.bits)):
                if w.support[r]:
                    self.at[h][b] = self.var[(j, r)] = len(self.var)
        self.price = np.array([self.windows[j].price for j, _ in self.var])

    def add(self, split, sets: Sequence[int], best: Sequence[float]) -> None:
        """The cuts of one iteration at ``split``: stage h's minimiser ``sets[h]`` (its slot
        mask, free slots included) of value ``best[h]`` (f_h there plus its priced slots'
        shares).  Values that are not finite are left out."""
        share = [dict() for _ in range(self.H)]
        for w, x in zip(self.windows, split):
            for r, (h, b) in enumerate(zip(w.stages, w.bits)):
                share[h][b] = float(x[r])
        for h in range(self.H):
            if not math.isfinite(best[h]):
                continue
            f = best[h] - sum(x for b, x in share[h].items() if sets[h] >> b & 1 and x > 0)
            old = self.cols[h].get(sets[h])
            self.cols[h][sets[h]] = f if old is None else min(old, f)

    def value(self, split) -> float:
        """m at a split: const + per stage the least cut (inf where a stage has none)."""
        lam = self._flat(split)
        total = self.const
        for h in range(self.H):
            if not self.cols[h]:
                return math.inf
            total += min(f + sum(lam[k] for b, k in self.at[h].items() if m >> b & 1)
                         for m, f in self.cols[h].items())
        return total

    def _flat(self, split) -> np.ndarray:
        """The split as one vector over the LP variables."""
        x = np.zeros(len(self.var))
        for (j, r), k in self.var.items():
            x[k] = split[j][r]
        return x

    def _cuts(self, unit: float):
        """The cuts as LP rows over (shares, theta): theta_h - lambda_h(T) <= f_h(T), in units
        of ``unit``, each stage's values less its least (a sparse matrix and its right side)."""
        nv = len(self.var)
        rows, cols, vals, rhs = [], [], [], []
        for h in range(self.H):
            base = min(self.cols[h].values())
            for m, f in self.cols[h].items():
                r = len(rhs)
                rows.append(r), cols.append(nv + h), vals.append(1.0)
                for b, k in self.at[h].items():
                    if m >> b & 1:
                        rows.append(r), cols.append(k), vals.append(-1.0)
                rhs.append((f - base) / unit)
        return coo_matrix((vals, (rows, cols)), shape=(len(rhs), nv + self.H)).tocsr(), np.array(rhs)

    def propose(self, center, radius: Optional[float]) -> Optional[List[np.ndarray]]:
        """The split maximising m within the box |lambda - center| <= radius x price (per
        share; ``radius=None``: over every split) on the split's constraints (per variable,
        shares over its window, >= 0; the caller projects it on the constraints against the
        LP's rounding); None where a stage has no cut or the LP fails.  The LP is in units
        of the largest price, each stage's cuts measured from its least value (well scaled
        in any cost unit)."""
        if any(not c for c in self.cols) or not len(self.var):
            return None
        unit = float(self.price.max())
        if not unit > 0:
            return None
        nv, H = len(self.var), self.H
        A, rhs = self._cuts(unit)
        Aeq = coo_matrix((np.ones(nv), ([j for j, _ in self.var], list(range(nv)))),
                         shape=(len(self.windows), nv + H)).tocsr()
        beq = np.array([w.price for w in self.windows]) / unit
        c = self._flat(center) / unit
        d = (1.0 if radius is None else radius) * self.price / unit
        lo, hi = np.maximum(0.0, c - d), np.minimum(self.price / unit, c + d)
        bounds = list(zip(lo, hi)) + [(None, None)] * H
        res = linprog(np.concatenate([np.zeros(nv), -np.ones(H)]), A_ub=A, b_ub=rhs, A_eq=Aeq, b_eq=beq,
                      bounds=bounds, method="highs")
        if res.status != 0:
            return None
        split = [np.zeros(len(w.stages)) for w in self.windows]
        for (j, r), k in self.var.items():
            split[j][r] = max(res.x[k] * unit, 0.0)
        return split
