"""The one angle convention of the project: angles wrapped to [-pi, pi).

World, agents and deploy all use these two functions; nothing else spells the formula.
``wrap`` takes a float or a numpy array (returns the same kind); ``wrap_f`` is the same formula
for one Python float without the type dispatch, for per-step scalar code.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["wrap", "wrap_f", "TWO_PI"]

TWO_PI = 2.0 * math.pi
_PI = math.pi


def wrap(a: NDArray[np.float64] | float) -> NDArray[np.float64] | float:
    """Wrap angle(s) to [-pi, pi): an ndarray gives an ndarray, anything else a float."""
    if isinstance(a, np.ndarray):
        return (a + np.pi) % TWO_PI - np.pi
    return float((a + _PI) % TWO_PI - _PI)


def wrap_f(a: float) -> float:
    """``wrap`` for one Python float: the same formula, no type dispatch."""
    return (a + _PI) % TWO_PI - _PI
