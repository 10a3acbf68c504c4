"""Mixed-radix numbering of schedules: one digit per observation (0 = never shared, d = the
d-th share time), so every distinct schedule has one number."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..structure import InfoStructure

__all__ = ["radix_tables", "digits", "digits_to_bits"]


def radix_tables(info: InfoStructure, prune: bool = False):
    """Mixed-radix enumeration tables; ``prune`` keeps only sharing at the label time."""
    choices = [[o for o in opts if not prune or info.options[o].share_time == info.options[o].label_time]
               for opts in info.choice_options]
    radices = np.array([1 + len(o) for o in choices if o], dtype=np.int64)
    opt_choice = np.zeros(info.n_options, dtype=np.int64)   # which observation
    opt_digit = np.full(info.n_options, -1, dtype=np.int64)  # digit value selecting it (-1: never)
    q = 0
    for opts in choices:
        if not opts:
            continue
        for d, o in enumerate(opts, start=1):
            opt_choice[o] = q
            opt_digit[o] = d
        q += 1
    return radices, opt_choice, opt_digit



def digits(index, radices, xp=jnp):
    """Schedule number(s) (non-negative) -> mixed-radix digits (..., q), one per observation."""
    # unsigned arithmetic (indices are >= 0): no sign fix-ups in % and //, a shorter program
    idx = xp.asarray(index, dtype=xp.int64).astype(xp.uint64)
    out = []
    for r in radices:
        r = xp.asarray(r, dtype=xp.uint64)
        out.append(idx % r)
        idx = idx // r
    if not out:
        return xp.zeros(idx.shape + (0,), dtype=xp.int64)
    return xp.stack(out, axis=-1).astype(xp.int64)



def digits_to_bits(index, radices, opt_choice, opt_digit, xp=jnp):
    """Schedule number(s) -> float64 bits (..., k); ``xp`` = jnp (traceable) or np (no compilation)."""
    dg = digits(index, radices, xp)
    if dg.shape[-1] == 0:
        return xp.zeros(dg.shape[:-1] + (len(opt_choice),), dtype=xp.float64)
    sel = dg[..., np.asarray(opt_choice, dtype=np.int64)] == np.asarray(opt_digit, dtype=np.int64)
    return sel.astype(xp.float64)


