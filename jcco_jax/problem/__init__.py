"""JCCO problems: the parameter pytree, the problem file format, the constructors, validation.

=================  ==========================================================
module             concern
=================  ==========================================================
``params``         :class:`Params`, :class:`Problem`: the pytrees (shapes there)
``release``        the named baseline structures and their release tables
``validate``       one check per piece of a problem, one line per mistake
``file_format``    ``jcco-problem/1``: decoding, encoding, load and save
``make``           :func:`make_problem`, :func:`time_invariant_problem`
=================  ==========================================================

The file format is ``jcco-problem/1`` (every key in docs/format.md).  Times and agents are
1-based in files and messages, as in the paper; arrays are 0-based.
"""

from __future__ import annotations

from .file_format import FORMAT, load_problem, problem_from_dict, problem_to_dict, save_problem
from .make import make_problem, time_invariant_problem
from .params import Params, Problem
from .release import STRUCTURES, release_table, structure_hint, turn_based_controller

__all__ = [
    "Params",
    "Problem",
    "STRUCTURES",
    "load_problem",
    "make_problem",
    "problem_from_dict",
    "problem_to_dict",
    "release_table",
    "save_problem",
    "structure_hint",
    "time_invariant_problem",
    "turn_based_controller",
]
