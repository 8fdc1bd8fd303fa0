"""Resampling for particle filters: systematic (numpy searchsorted).

Systematic resampling (Kitagawa 1996; filterpy.monte_carlo.systematic_resample): with one uniform
offset u ~ U[0, 1), positions p_i = (u + i) / N, i = 0..N-1, and index_i = the first j with
p_i < C_j, C = cumsum(w). That is exactly ``searchsorted(C, p, side="right")``, O(N log N) in C
instead of a Python loop. Given the same u, the indices equal filterpy's (tests/unit).

Randomness is passed in (`rng: np.random.Generator`); nothing here touches the global np.random.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

__all__ = ["systematic_indices", "systematic_resample"]


def systematic_indices(weights: FloatArray, offset: float) -> IntArray:
    """Systematic resampling indices (N,) for normalised weights (N,) and an offset in [0, 1).

    index_i = min{ j : (offset + i) / N < cumsum(w)_j }. The last cumulative sum is forced to 1 so
    round-off can never index past the end.
    """
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 1 or w.size == 0:
        raise ValueError(f"weights must have shape (N,) with N >= 1, got {w.shape}")
    if not 0.0 <= offset < 1.0:
        raise ValueError(f"offset must be in [0, 1), got {offset}")
    n = w.size
    c = np.cumsum(w)
    c[-1] = max(c[-1], 1.0)
    positions = (offset + np.arange(n)) / n
    return np.searchsorted(c, positions, side="right")


def systematic_resample(weights: FloatArray, rng: np.random.Generator) -> IntArray:
    """Systematic resampling indices (N,) with the offset drawn from `rng` (one uniform)."""
    return systematic_indices(weights, float(rng.random()))

