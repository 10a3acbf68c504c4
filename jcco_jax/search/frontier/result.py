"""The frontier's answer: Pareto points, envelope pieces of J*(lambda), and the whole."""

from __future__ import annotations

import math
import time
from typing import List, NamedTuple, Sequence

import numpy as np

from ..envelope import Piece, piece_proven

__all__ = ["FrontierPoint", "EnvelopePiece", "Frontier", "envelope_pieces", "finish"]


class FrontierPoint(NamedTuple):
    """One Pareto point: least control cost with at most ``elements`` shared elements.

    bits: (k,) a schedule attaining it (spec order); lower: a proven lower bound on the
    least control cost at this element count (= control_cost where proven)."""

    elements: int
    control_cost: float
    bits: np.ndarray
    lower: float
    proven_optimal: bool


class EnvelopePiece(NamedTuple):
    """J*(lambda) = control_cost + lambda communication_cost for lambda_from <= lambda <=
    lambda_to (inf for the last piece); bits: the schedule optimal there; lower: a proven
    lower bound on J* at ``lambda_eval`` (= lambda_from); lower_to: one at lambda_to (the
    last piece: on J*'s limit); proven_optimal: J* is this line over the whole piece (both
    ends proven, :func:`~jcco_jax.search.envelope.piece_proven`)."""

    lambda_from: float
    lambda_to: float
    control_cost: float
    communication_cost: float
    bits: np.ndarray
    lower: float
    lambda_eval: float
    proven_optimal: bool
    lower_to: float = -math.inf


class Frontier(NamedTuple):
    """points: Pareto set in ascending elements, strictly decreasing control cost;
    envelope: pieces of J*(lambda) in ascending lambda; method; exact (every point and piece
    proven, and the points complete); max_elements: elements of sharing every observation;
    evaluations: oracle calls (the bounded method: distinct bounded searches); seconds;
    points_complete: every element count between two points is proven to have the first's
    least control cost (no Pareto point missing)."""

    points: List[FrontierPoint]
    envelope: List[EnvelopePiece]
    method: str
    exact: bool
    no_sharing_control: float
    full_sharing_control: float
    max_elements: int
    evaluations: int
    seconds: float
    points_complete: bool = True


def envelope_pieces(pieces: Sequence[Piece]) -> List[EnvelopePiece]:
    """The envelope search's pieces as the answer gives them."""
    return [EnvelopePiece(lambda_from=p.lo, lambda_to=p.hi, control_cost=p.line.control,
                          communication_cost=p.line.comm, bits=p.line.bits, lower=p.lower_lo, lambda_eval=p.lo,
                          proven_optimal=piece_proven(p), lower_to=p.lower_hi) for p in pieces]


def finish(points: List[FrontierPoint], pieces: Sequence[Piece], *, method: str, no_share: float, full: float,
           E: int, evaluations: int, t0: float, complete: bool = True) -> Frontier:
    """The answer: exact where the points are complete and every point and piece is proven."""
    env = envelope_pieces(pieces)
    exact = complete and all(p.proven_optimal for p in points) and all(p.proven_optimal for p in env)
    return Frontier(points=points, envelope=env, method=method, exact=exact, no_sharing_control=no_share,
                    full_sharing_control=full, max_elements=E, evaluations=evaluations,
                    seconds=time.perf_counter() - t0, points_complete=complete)
