"""Vectorised particle filter for the leader pose from landmark bearings.

State x = [p_x, p_y, theta] (m, m, rad); model of agents/estimation/leader_model.py:

    x_{k+1} = f(x_k, u_k) + q_k,  q_k ~ N(0, Q),  Q = diag(process_std^2)       (per step)
    z_k     = h(x_k) + r_k,       r_k ~ N(0, R),  R = bearing_std^2 I_K           (K landmarks)

The filter composes a particle storage with one proposal:

* ``ParticleSet`` (pf_particles.py): N particles in a (3, N) structure-of-arrays store with their
  weights; reweighting, N_eff = 1 / sum(w^2), systematic resampling when N_eff < ratio N (with
  optional moment restoration and Liu-West jitter), and the read-out.
* a proposal (``PROPOSALS``): what predict and update do to the particles, and the log-likelihoods
  they are weighted by: ``"bootstrap"`` and ``"linearized"`` (pf_proposals.py), ``"gaussian_sum"``
  (default; pf_gaussian_sum.py: every particle the mean of a kernel N(x_i, P) with a shared P).

Each step: ``predict(v, w, dt_s)`` moves every particle along the arc of the step (chord and turn
computed here once); ``update(z_rad (K,), valid (K,))`` selects the usable bearings, the proposal
moves the particles and returns log-likelihoods, the particle set reweights and resamples.
``estimate()`` returns (mean (3,), cov (3, 3)): weighted mean with the circular mean of theta, and
the weighted covariance of residuals wrapped about it, plus the kernel covariance P (0 for the
sampling proposals). Particle headings are kept unwrapped between resamples (only residuals and
read-outs wrap). K = 0 landmarks (or no valid bearing): prediction only. Randomness comes only from
the `rng` passed in (initial particles, process noise, resampling, jitter: one stream, in that
order of use); a seeded filter repeats bit for bit.
"""

from __future__ import annotations

import math
from types import MappingProxyType
from typing import Literal, Mapping

import numpy as np
from numpy.typing import NDArray

from agents.estimation.leader_model import check_shape
from agents.estimation.pf_gaussian_sum import GaussianSum
from agents.estimation.pf_particles import ParticleSet
from agents.estimation.pf_proposals import Bootstrap, Linearized, Proposal
from protocol.angles import wrap
from protocol.scenario import PFParams

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = ["BearingParticleFilter", "PROPOSALS"]

ProposalName = Literal["bootstrap", "linearized", "gaussian_sum"]
PROPOSALS: Mapping[str, type[Proposal]] = MappingProxyType(
    {"bootstrap": Bootstrap, "linearized": Linearized, "gaussian_sum": GaussianSum})


class BearingParticleFilter:
    """Particle filter over the leader pose x = [p_x, p_y, theta] (m, m, rad) from K bearings.

    Args:
        params: PFParams (n_particles, process_std per step, bearing_std_rad, resample_ess_ratio,
            init_mean, init_std). Initial particles ~ N(init_mean, diag(init_std^2)), equal weights
            (for "gaussian_sum", the spread part of that prior; see pf_gaussian_sum.py).
        landmarks_xy: (K, 2) landmark positions (m); K = 0 gives a prediction-only filter.
        rng: the filter's own generator (scenario.rng('agent', robot_id)).
        n_particles: overrides params.n_particles.
        proposal: a name of PROPOSALS: "gaussian_sum" (default), "linearized" or "bootstrap".
        jitter_bandwidth: regularisation bandwidth h in [0, 1) after each resample; 0 = off.
        preserve_moments: restore the weighted mean/covariance after each resample.
        prior_split: share s in (0, 1] of the prior covariance carried by the particle spread
            ("gaussian_sum" only; the kernels carry 1 - s).

    Attributes: ``particle_set`` (ParticleSet), ``proposal`` (the Proposal; ``proposal.name``).
    """

    def __init__(
        self,
        params: PFParams,
        landmarks_xy: FloatArray,
        rng: np.random.Generator,
        *,
        n_particles: int | None = None,
        proposal: ProposalName = "gaussian_sum",
        jitter_bandwidth: float = 0.0,
        preserve_moments: bool = True,
        prior_split: float = 0.5,
    ) -> None:
        lm = np.asarray(landmarks_xy, dtype=np.float64)
        self.landmarks_xy = check_shape("landmarks_xy", lm.reshape(0, 2) if lm.size == 0 else lm, (None, 2))
        cls = PROPOSALS.get(proposal)
        if cls is None:
            raise ValueError(f"proposal must be one of {', '.join(map(repr, PROPOSALS))}, got {proposal!r}")
        if not 0.0 <= jitter_bandwidth < 1.0:
            raise ValueError(f"jitter_bandwidth must be in [0, 1), got {jitter_bandwidth}")
        if not 0.0 < prior_split <= 1.0:
            raise ValueError(f"prior_split must be in (0, 1], got {prior_split}")
        self.n = int(params.n_particles if n_particles is None else n_particles)
        if self.n < 1:
            raise ValueError(f"n_particles must be >= 1, got {self.n}")
        self.k = self.landmarks_xy.shape[0]
        self.rng = rng
        self._lm_list = self.landmarks_xy.tolist()
        ps = self.particle_set = ParticleSet(self.n, rng, ess_ratio=float(params.resample_ess_ratio),
                                             preserve_moments=bool(preserve_moments),
                                             jitter_bandwidth=float(jitter_bandwidth))
        self.proposal: Proposal = cls(ps, params, self.landmarks_xy, self._lm_list, rng, prior_split)
        split = self.proposal.particle_share
        mean0 = np.asarray(params.init_mean, dtype=np.float64)
        std0 = np.asarray(params.init_std, dtype=np.float64)
        x0 = mean0 + math.sqrt(split) * std0 * rng.standard_normal((self.n, 3))
        x0[:, 2] = wrap(x0[:, 2])
        ps.X[...] = x0.T
        self._Pbuf = np.empty((3, 3))  # P for estimate()

    # ---- state -------------------------------------------------------------------------------------
    @property
    def P(self) -> FloatArray:
        """(3, 3) shared kernel covariance ("gaussian_sum"; zeros otherwise)."""
        return self.proposal.P

    @property
    def particles(self) -> FloatArray:
        """(N, 3) view of the particle states [p_x, p_y, theta] (theta possibly unwrapped)."""
        return self.particle_set.X.T

    @particles.setter
    def particles(self, value: FloatArray) -> None:
        self.particle_set.X[...] = check_shape("particles", value, (self.n, 3)).T
        self.particle_set.changed()

    @property
    def weights(self) -> FloatArray:
        """(N,) normalised particle weights (a copy; assign to set them)."""
        return self.particle_set.w.copy()

    @weights.setter
    def weights(self, value: FloatArray) -> None:
        self.particle_set.w[...] = check_shape("weights", value, (self.n,))
        self.particle_set.changed()

    @property
    def n_eff(self) -> float:
        """Effective sample size 1 / sum(w^2) after the last update."""
        return self.particle_set.n_eff

    @property
    def resample_count(self) -> int:
        return self.particle_set.resample_count

    # ---- steps ------------------------------------------------------------------------------------
    def predict(self, v: float, w: float, dt_s: float) -> None:
        """Propagate every particle through f over dt with input (v m/s, w rad/s)."""
        if not (math.isfinite(v) and math.isfinite(w) and dt_s > 0):
            raise ValueError(f"predict needs finite v, w and dt_s > 0, got v={v}, w={w}, dt_s={dt_s}")
        dth = w * dt_s
        chord = v * dt_s if abs(dth) < 1e-9 else 2.0 * v / w * math.sin(dth / 2.0)
        self.proposal.predict(chord, dth)

    def update(self, z_rad: FloatArray, valid: BoolArray | None = None) -> None:
        """Weight (and, for "linearized"/"gaussian_sum", move) particles with bearings z (K,) rad.

        `valid` (K,) bool marks which bearings were seen; invalid or non-finite entries are ignored.
        No usable bearing: only the pending process noise is applied.
        """
        z = np.asarray(z_rad, dtype=np.float64)
        if z.shape != (self.k,):
            raise ValueError(f"z_rad must have shape ({self.k},), got {z.shape}")
        zl = z.tolist()
        isfinite = math.isfinite
        if valid is None:
            used = [isfinite(b) for b in zl]
        else:
            mask = np.asarray(valid, dtype=bool)
            if mask.shape != (self.k,):
                raise ValueError(f"valid must have shape ({self.k},), got {mask.shape}")
            # K is small: Python lists beat ndarray & / any / all; a non-finite bearing is never used
            used = [ok and isfinite(b) for ok, b in zip(mask.tolist(), zl)]
        self.update_lists(zl, used)

    def update_lists(self, zl: list, used: list) -> None:
        """update() on already validated input: bearings zl (K floats), used (K bools; True only where the
        bearing was seen and is finite). LeaderCore calls this directly with Python lists."""
        if not any(used):
            self.proposal.apply_noise()
            return
        if all(used):
            lm, zvl, lml = self.landmarks_xy, zl, self._lm_list
        else:
            lm = self.landmarks_xy[np.array(used)]
            zvl = [b for b, ok in zip(zl, used) if ok]
            lml = lm.tolist()
        self.particle_set.reweight(self.proposal.update(zvl, lm, lml))

    def estimate(self) -> tuple[FloatArray, FloatArray]:
        """(mean (3,), cov (3, 3)): weighted mean with circular mean of theta; wrapped residuals;
        plus the kernel covariance P (the spread of the kernel means for "gaussian_sum")."""
        prop = self.proposal
        if prop.noise_pending:
            prop.apply_noise()
        mean, cov = self.particle_set.moments()
        p00, p01, p02, p11, p12, p22 = prop.p6
        P = self._Pbuf
        P[0, 0], P[0, 1], P[0, 2] = p00, p01, p02
        P[1, 0], P[1, 1], P[1, 2] = p01, p11, p12
        P[2, 0], P[2, 1], P[2, 2] = p02, p12, p22
        np.add(cov, P, cov)
        return mean, cov
