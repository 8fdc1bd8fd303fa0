"""The leader's filters by name: the one table LeaderCore, the experiments and the benchmarks use.

Every constructor has the same signature,

    make(params: PFParams, landmarks_xy (K, 2) m, rng: np.random.Generator, *,
         n_particles: int | None = None, pf_options: dict | None = None) -> filter

and returns an object with ``predict(v, w, dt_s)``, ``update(z_rad (K,), valid (K,) | None)`` and
``estimate() -> (mean (3,), cov (3, 3))``. The PF ("pf", the paper's choice) uses `rng`,
`n_particles` (None: params.n_particles) and `pf_options` (keyword options of
BearingParticleFilter: proposal, jitter_bandwidth, preserve_moments, prior_split); the EKF and the
EIF are deterministic and built from the same PFParams (prior, Q, R), so they ignore all three
(one call site can then build every filter from the same arguments, as Tables 1-2 do).
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Callable, Literal, Mapping

import numpy as np
from numpy.typing import NDArray

from agents.estimation.ekf import BearingEIF, BearingEKF
from agents.estimation.particle_filter import BearingParticleFilter
from protocol.scenario import PFParams

FloatArray = NDArray[np.float64]
LeaderFilter = BearingParticleFilter | BearingEKF | BearingEIF
LeaderFilterName = Literal["pf", "ekf", "eif"]
Constructor = Callable[..., LeaderFilter]

__all__ = ["LEADER_FILTERS", "LeaderFilter", "LeaderFilterName", "make_leader_filter"]


def _pf(params: PFParams, landmarks_xy: FloatArray, rng: np.random.Generator, *,
        n_particles: int | None = None, pf_options: dict | None = None) -> BearingParticleFilter:
    return BearingParticleFilter(params, landmarks_xy, rng, n_particles=n_particles, **(pf_options or {}))


def _ekf(params: PFParams, landmarks_xy: FloatArray, rng: np.random.Generator, *,
         n_particles: int | None = None, pf_options: dict | None = None) -> BearingEKF:
    return BearingEKF.from_pf_params(params, landmarks_xy)


def _eif(params: PFParams, landmarks_xy: FloatArray, rng: np.random.Generator, *,
         n_particles: int | None = None, pf_options: dict | None = None) -> BearingEIF:
    return BearingEIF.from_pf_params(params, landmarks_xy)


LEADER_FILTERS: Mapping[str, Constructor] = MappingProxyType({"pf": _pf, "ekf": _ekf, "eif": _eif})


def make_leader_filter(name: str, params: PFParams, landmarks_xy: FloatArray, rng: np.random.Generator, *,
                       n_particles: int | None = None, pf_options: dict | None = None) -> LeaderFilter:
    """The leader filter registered as `name` (see LEADER_FILTERS); a ValueError names the known ones."""
    make = LEADER_FILTERS.get(name)
    if make is None:
        known = ", ".join(repr(k) for k in LEADER_FILTERS)
        raise ValueError(f"unknown leader filter {name!r}; known: {known}")
    return make(params, landmarks_xy, rng, n_particles=n_particles, pf_options=pf_options)
