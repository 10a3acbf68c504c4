"""From relaxed weights to schedules: rounding, and an exact best-improvement local search.

Every schedule the local search considers is costed exactly by the Theorem 4 path
(:func:`jcco_jax.schedule.batched_control_cost`), so its result is never worse than its
start.  Host-side NumPy around batched device calls; k is the number of sharing options.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax.numpy as jnp
import numpy as np

from .. import certificate as cert
from ..schedule import batched_control_cost
from ..structure import InfoStructure

__all__ = ["round_weights", "local_search", "LocalSearchResult", "option_observation", "single_moves", "pair_moves",
           "batch_size", "exact_control_costs"]


class LocalSearchResult(NamedTuple):
    """What :func:`local_search` found.

    bits: (k,) int64 the final schedule; total_cost: its control + communication cost;
    control_cost: its control cost; rounds: the rounds run; evaluations: the neighbouring
    schedules costed exactly (the start not counted).
    """

    bits: np.ndarray
    total_cost: float
    control_cost: float
    rounds: int
    evaluations: int


def option_observation(info: InfoStructure) -> np.ndarray:
    """(k,) int: the observation (index into ``info.choice_options``) each option shares."""
    out = np.zeros(info.n_options, np.int64)
    for q, opts in enumerate(info.choice_options):
        out[list(opts)] = q
    return out


def round_weights(info: InfoStructure, weights, threshold: float = 0.5) -> np.ndarray:
    """0/1 schedule(s) from weights.

    Args:
        info: the compiled structure.
        weights: (..., k) weights.
        threshold: w >= threshold shares.

    Returns:
        (..., k) int64 bits; an observation selected at several times keeps its earliest
        share (same information, one price).

    Example:
        >>> import jcco_jax
        >>> from jcco_jax.relaxation import round_weights
        >>> info = jcco_jax.compile_structure(jcco_jax.load_problem("examples/paper_example.json"))
        >>> round_weights(info, [0.9, 0.2, 0.5, 0.7]).tolist()
        [1, 0, 1, 1]
    """
    w = np.asarray(weights)
    bits = (w >= threshold).astype(np.int64)
    for opts in info.choice_options:            # sorted by share time
        opts = list(opts)
        sub = bits[..., opts]
        first = np.cumsum(sub, axis=-1) == 1
        bits[..., opts] = sub * first
    return bits


def single_moves(bits: np.ndarray, same_obs: np.ndarray) -> np.ndarray:
    """Every single move from ``bits`` (k,): row o toggles option o (switching it on
    clears the observation's other share times): (k, k).  ``same_obs`` (k, k) bool: the
    two options share the same observation."""
    nb = np.where(same_obs, 0, bits[None, :])
    np.fill_diagonal(nb, 1 - bits)
    return nb


def pair_moves(single: np.ndarray, same_obs: np.ndarray, moves: np.ndarray) -> np.ndarray:
    """Two single moves (rows ``moves`` of ``single`` (k, k)) on different observations: (P, k)."""
    ia, ib = np.triu_indices(len(moves), 1)
    ia, ib = moves[ia], moves[ib]
    keep = ~same_obs[ia, ib]
    ia, ib = ia[keep], ib[keep]
    return np.where(same_obs[ib], single[ib], single[ia])


def batch_size(k: int, chunk: int = 1024) -> int:
    """One padded batch shape per problem (a power of two >= k + 1, at most ``chunk``)."""
    return min(chunk, 1 << int(np.ceil(np.log2(k + 1))))


def exact_control_costs(params, layout, bits, size: int) -> np.ndarray:
    """Theorem 4 control costs (m,) of the schedules ``bits`` (m, k), in padded batches of
    ``size`` (one compiled shape)."""
    out = []
    for s in range(0, bits.shape[0], size):
        b = bits[s:s + size]
        bb = np.concatenate([b, np.repeat(b[:1], size - b.shape[0], axis=0)])
        out.append(np.asarray(batched_control_cost(params, layout, jnp.asarray(bb, jnp.float64)))[: b.shape[0]])
    return np.concatenate(out)


def local_search(info: InfoStructure, params, layout, bits, *, max_rounds: Optional[int] = None,
                 chunk: Optional[int] = None, allowed=None, pairs="auto",
                 start_control: Optional[float] = None) -> LocalSearchResult:
    """Best-improvement descent, every schedule costed exactly (Theorem 4).

    Moves: single moves (share an observation at another allowed time, or stop sharing it),
    and, when no single move improves, pairs of single moves on two observations.

    Args:
        info: the compiled structure; params, layout: the problem's JAX arrays.
        bits: (k,) the starting schedule.
        max_rounds: at most this many rounds (None: until no move improves).
        chunk: the batch of schedules costed per device call (default :func:`batch_size`).
        allowed: (k,) bool, the options a move may switch on (default: all).
        pairs: pair moves: True, False or "auto" (when at most 64 options are allowed).
        start_control: the control cost of ``bits`` when the caller already has it.

    Returns:
        :class:`LocalSearchResult` (bits (k,), total_cost, control_cost, rounds, evaluations);
        never worse than ``bits``.
    """
    option_cost = np.asarray(layout.option_cost)
    obs = option_observation(info)
    same_obs = obs[:, None] == obs[None, :]
    allowed = np.ones(info.n_options, bool) if allowed is None else np.asarray(allowed, bool)
    bits = np.asarray(bits, np.int64)
    use_pairs = (int(allowed.sum()) <= 64) if pairs == "auto" else bool(pairs)
    chunk = chunk or batch_size(info.n_options)
    ctrl = (float(exact_control_costs(params, layout, bits[None], chunk)[0]) if start_control is None
            else float(start_control))
    best = ctrl + float(bits @ option_cost)
    rounds = evals = 0
    while info.n_options and (max_rounds is None or rounds < max_rounds):
        moves = np.flatnonzero(allowed | (bits > 0))
        single = single_moves(bits, same_obs)
        improved = False
        for nb in (single[moves], pair_moves(single, same_obs, moves) if use_pairs else None):
            if nb is None or nb.shape[0] == 0:
                continue
            c = exact_control_costs(params, layout, nb, chunk)
            tot = c + nb @ option_cost
            evals += nb.shape[0]
            j = int(np.argmin(tot))
            if tot[j] < best - cert.tie_tolerance(best, rtol=1e-12):
                bits, best, ctrl, improved = nb[j], float(tot[j]), float(c[j]), True
                break
        rounds += 1
        if not improved:
            break
    return LocalSearchResult(bits=bits, total_cost=best, control_cost=ctrl, rounds=rounds, evaluations=evals)
