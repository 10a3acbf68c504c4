"""The problem's pytrees: :class:`Params` (the numeric data) and :class:`Problem`.

Shapes (``H`` horizon, ``dx`` state dimension, ``dy = sum_i d_y^i``, ``du = sum_i d_u^i``):

============  ===================  ==============================================
field         shape                meaning
============  ===================  ==============================================
A             (H, dx, dx)          A_h
B             (H, dx, du)          [B_{1,h} ... B_{n,h}]
E             (H, dy, dx)          [E_{1,h}; ...; E_{n,h}]
Sigma_1       (dx, dx)             covariance of X_1
Sigma_0       (H, dx, dx)          process noise covariance Sigma_{0,h}
Sigma_obs     (H, dy, dy)          block-diagonal observation noise covariance
Q1            (H + 1, dx, dx)      state cost, the last one terminal
Q2            (H, du, du)          joint control cost
============  ===================  ==============================================
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional, Tuple

from ..types import Arr, Float

__all__ = ["Params", "Problem"]


class Params(NamedTuple):
    """The numeric data of a problem: a pytree of float64 arrays (shapes in the module doc).

    Stack several Params of one size along a new leading axis to vmap over instances.
    """

    A: Float[Arr, "H dx dx"]
    B: Float[Arr, "H dx du"]
    E: Float[Arr, "H dy dx"]
    Sigma_1: Float[Arr, "dx dx"]
    Sigma_0: Float[Arr, "H dx dx"]
    Sigma_obs: Float[Arr, "H dy dy"]
    Q1: Float[Arr, "H+1 dx dx"]
    Q2: Float[Arr, "H du du"]


class Problem(NamedTuple):
    """A validated JCCO problem: static description plus :class:`Params`.

    ``release[i][t]`` is the 1-based time at which Y_{i+1,t+1} becomes common before
    sharing, or None when the baseline never releases it; ``alpha[i]`` is agent i+1's
    price per shared observation element.
    """

    name: str
    horizon: int
    agents: int
    state_dim: int
    obs_dims: Tuple[int, ...]
    control_dims: Tuple[int, ...]
    release: Tuple[Tuple[Optional[int], ...], ...]
    baseline: Tuple[Tuple[str, Any], ...]
    alpha: Tuple[float, ...]
    params: Params

    @property
    def baseline_dict(self) -> dict:
        return dict(self.baseline)
