"""What a bounded search may spend: limits, time shares and the phases' own settings.

Every number that decides *when* a phase of :func:`~jcco_jax.search.bounded.bounded_search`
stops is here, in one place.  A phase's time share is the part of the time limit, counted
from the search's start, by which it must have stopped (docs/bounded.md, "The phases").
"""

from __future__ import annotations

import math
from numbers import Integral, Real
from typing import NamedTuple, Optional, Tuple

from ...errors import ProblemError
from .. import lagrangian as lag

__all__ = ["DEFAULT_TIME_LIMIT", "MAX_NODES", "CHAIN_MAX", "PERSPECTIVE_MAX_WORK", "LATENT_MIN_WORK",
           "PERSPECTIVE_MIN_VARIABLES",
           "DUAL_PROGRESS", "DUAL_STAGE_NODES", "COVER_NODES", "Settings"]

#: Seconds a bounded search runs by default when it cannot prove optimality sooner.
DEFAULT_TIME_LIMIT = 60.0
#: Open nodes held at most (about 0.5 kB each); past it the search stops with its bound.
MAX_NODES = 2_000_000
#: Where the perspective bound is used, an exclusion child is expanded into up to twice its
#: parent's chain (1, 2, 4, ... up to this): the children that share one of the next
#: variables, and the node that shares none of them (docs/bounded.md, "The search").
CHAIN_MAX = 32
#: ``perspective=None`` leaves the perspective bound out where one iteration's products
#: (du n (du + n) multiply-adds, du controls, n = n_Z) exceed this: its first batch could
#: outlast a time limit before it is ever timed.
PERSPECTIVE_MAX_WORK = 1e7
#: With the structured form, the latent dual (docs/bounded.md, "The latent dual") replaces
#: the primal structured kernel where the latter's iteration work passes this (about 170
#: agents at d_x = 3): at one-step delay n = 100, H = 10, d_x = 4 the primal kernel proved
#: in 8.3 and 0.8 s where the latent dual took 28.2 and 8.4 s; at n = 300, H = 4 the latent
#: dual proved the harder one-price instance (seed 111, price 0.01) in 33.8 s, where the
#: primal kernel left gap 4.4e-4 at 60 s.
LATENT_MIN_WORK = 2e6
#: Components of one stage with more free variables than this use the perspective bound by
#: default (where windows overlap it does not raise the bound in time, docs/bounded.md).
PERSPECTIVE_MIN_VARIABLES = 12
#: The window dual stops (and its support stops growing) once its last k = 8 iterations
#: raised the bound by less than 10 % of the gap 8 iterations before; the dual tree then
#: gets the time (docs/bounded.md, "The dual tree").
DUAL_PROGRESS = (8, 0.1)
#: Open nodes a window-dual stage search holds at most; past it its proven bound is used.
DUAL_STAGE_NODES = 20_000
#: Nodes kept for restarts (about 0.3 kB each): a one-stage search's cover at most, and the
#: covers one stage solver keeps, all stages together (:mod:`.restart`); past it a search
#: keeps none (its next search starts from its root) and the oldest stage's cover is dropped.
COVER_NODES = 250_000


class Settings(NamedTuple):
    """The bounded search's settings (every field has the default the search uses).

    setup_share:      the branching order's single-share gains stop by this share of the limit
    relaxation_share: the own-time relaxation (where windows overlap) stops by this share
    greedy_share:     the greedy incumbent takes at most this share of the time *left*
    dual_share:       the window dual stops by this share of the limit
    dual_tree_share:  the dual tree stops by this share; the tree search gets the rest
    dual_progress:    (k, fraction): the window dual's stall rule (:data:`DUAL_PROGRESS`)
    dual_iterations:  the window dual's subgradient iterations at most, in all
    dual_stage_nodes: open nodes of one window-dual stage search at most
    dual_bundle:      the window dual's step: the bundle step (True, :mod:`..cutting_plane`)
                      or Polyak steps (False, the default)
    support_size:     the window dual's first support: slots per stage besides the own time
    stall_grow:       slots per stage the support grows by where the dual's ascent stalls
                      (:data:`.lagrangian.STALL_GROW_SIZE`; 0: a stall ends the dual)
    dual_tree_nodes:  the dual tree's nodes at most (None: :data:`.lagrangian.BRANCH_NODES`)
    chain:            the longest exclusion chain (None: :data:`CHAIN_MAX` with the
                      perspective bound, 1 without)
    """

    setup_share: float = 0.25
    relaxation_share: float = 0.5
    greedy_share: float = 0.3
    dual_share: float = 0.8
    dual_tree_share: float = 0.95
    dual_progress: Tuple[int, float] = DUAL_PROGRESS
    dual_iterations: int = lag.MAX_ITERATIONS
    dual_stage_nodes: int = DUAL_STAGE_NODES
    dual_bundle: bool = False
    support_size: int = lag.SUPPORT_SIZE
    dual_tree_nodes: Optional[int] = None
    chain: Optional[int] = None
    stall_grow: int = lag.STALL_GROW_SIZE

    def checked(self) -> "Settings":
        """These settings, or a ProblemError naming the first field out of its range."""
        for name in _SHARES:
            _need(name, getattr(self, name), _is_real(getattr(self, name)) and 0.0 <= getattr(self, name) <= 1.0,
                  "a share of the time limit in [0, 1]")
        for name, least in _COUNTS:
            value = getattr(self, name)
            _need(name, value, (value is None and name in _OPTIONAL) or (_is_int(value) and value >= least),
                  f"an integer >= {least}" + (" or None" if name in _OPTIONAL else ""))
        k = self.dual_progress
        _need("dual_progress", k, k is None or (isinstance(k, tuple) and len(k) == 2 and _is_int(k[0]) and k[0] >= 1
                                                and _is_real(k[1]) and k[1] >= 0.0),
              "(iterations >= 1, fraction >= 0) or None")
        _need("dual_bundle", self.dual_bundle, isinstance(self.dual_bundle, bool), "True or False")
        return self


_SHARES = ("setup_share", "relaxation_share", "greedy_share", "dual_share", "dual_tree_share")
_COUNTS = (("dual_iterations", 0), ("dual_stage_nodes", 0), ("support_size", 0), ("dual_tree_nodes", 0),
           ("chain", 1), ("stall_grow", 0))                  # (field, least value)
_OPTIONAL = ("dual_tree_nodes", "chain")


def _is_real(x) -> bool:
    return isinstance(x, Real) and not isinstance(x, bool) and math.isfinite(x)


def _is_int(x) -> bool:
    return isinstance(x, Integral) and not isinstance(x, bool)


def _need(name: str, value, ok: bool, what: str) -> None:
    if not ok:
        raise ProblemError(f"Settings.{name}={value!r}: expected {what}")
