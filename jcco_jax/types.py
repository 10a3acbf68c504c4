"""Array types with named dimensions (jaxtyping), for the annotations of the pytrees and pure functions.

The annotations document shapes; ``tests/test_types.py`` checks every annotated pytree of
the paper example and of random problems against them, binding each dimension name once
per pytree.  The names:

=======  ======================================================================
name     meaning
=======  ======================================================================
H        horizon; ``H+1`` the stages of the layout (the virtual stage 0 included)
n        agents
dx       state dimension
dy       sum of the observation dimensions d_y^i
du       sum of the control dimensions d_u^i
nV       components of V_{h+1} = [X_{h+1}; Y_{h+1}; slots of Z_h] (padded to one size)
nZ       components of Z_h = [X_h; observations that may still be private at h]
nm       leading components of V that some schedule may measure
nq       free prescription entries of one stage (agents' own private slots)
k        sharing options (the spec's bit order)
d        the largest d_y^i
m        the most slots (observations that may be private) at one time
S        slot states of one time, 2^m
r        restricted dimension of one stage problem (X and the slots it needs)
batch    a batch (schedules or instances)
=======  ======================================================================

``Arr`` accepts a JAX or a NumPy array: the pytrees are built in NumPy and converted with
:func:`jcco_jax._numerics.as_jax` before the jitted functions see them.
"""

from __future__ import annotations

from typing import Union

import jax
import numpy as np
from jaxtyping import Float, Int, Shaped

__all__ = ["Arr", "Float", "Int", "Shaped", "DIMENSIONS"]

#: A JAX or NumPy array.
Arr = Union[jax.Array, np.ndarray]

#: The dimension names used in the annotations (the table above).
DIMENSIONS = ("H", "n", "dx", "dy", "du", "nV", "nZ", "nm", "nq", "k", "d", "m", "S", "r", "batch")
