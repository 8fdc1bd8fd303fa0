"""Proposals of the leader's particle filter: what predict and update do to the particle set.

Model (agents/estimation/leader_model.py), state x = [p_x, p_y, theta] (m, m, rad), K landmarks:

    x_{k+1} = f(x_k, u_k) + q_k,  q_k ~ N(0, Q),  Q = diag(process_std^2)       (per step)
    z_k     = h(x_k) + r_k,       r_k ~ N(0, R),  R = bearing_std^2 I_K

A proposal moves the particles of a ParticleSet (pf_particles.py) and returns the log-likelihoods
(N,) by which ``ParticleSet.reweight`` weights them. This module: the base class and the two
sampling proposals; the Gaussian-sum proposal (the default) is in pf_gaussian_sum.py.

* ``Bootstrap``: x_i = f(x_i) + q_i,  w_i *= N(wrap(z - h(x_i)); 0, R).
* ``Linearized`` (Doucet, Godsill, Andrieu 2000, optimal proposal with local linearisation): per
  particle m = f(x_i), H = dh/dx(m) (K, 3), S = H Q H^T + R, G = Q H^T S^-1, nu = wrap(z - h(m));
  sample N(m + G nu, (I - G H) Q) by the perturbed-observation identity
  x = m + q + G (nu - H q - r), q ~ N(0, Q), r ~ N(0, R) (exact for the linearised model, no
  Cholesky per particle), and weight by the predictive likelihood w_i *= N(nu; 0, S).

The sampling proposals move the particles by f at ``predict`` and draw the process noise when the
step's use of it is known: at the next ``update`` (or ``predict``/``estimate``: ``apply_noise``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agents.estimation.pf_particles import ParticleSet, wrap_residuals
from protocol.scenario import PFParams

FloatArray = NDArray[np.float64]

__all__ = ["Proposal", "Bootstrap", "Linearized"]


class Proposal:
    """Base of the proposals: the model's noise, the particle set, and a shared kernel covariance P.

    Every particle i stands for the kernel N(x_i, P); P = 0 (point masses) unless the proposal
    carries one (Gaussian sum). ``particle_share`` is the share of the prior covariance the initial
    particle spread carries (the kernels carry the rest).

    Args:
        particles: the filter's ParticleSet.
        params: PFParams (process_std per step, bearing_std_rad, init_std).
        landmarks_xy: (K, 2) landmark positions (m), the filter's array; lm_list: the same as lists
            (the filter passes these very objects to ``update`` when every bearing is used).
        rng: the filter's generator.
        prior_split: share of the prior covariance carried by the particle spread (see subclasses).
    """

    name = ""
    noise_pending = False  # sampling proposals: f applied, q not yet drawn

    def __init__(self, particles: ParticleSet, params: PFParams, landmarks_xy: FloatArray, lm_list: list,
                 rng: np.random.Generator, prior_split: float) -> None:
        self.ps = particles
        self.rng = rng
        self.landmarks_xy = landmarks_xy
        self.lm_list = lm_list
        self.k = landmarks_xy.shape[0]
        self.q_std = np.asarray(params.process_std, dtype=np.float64)
        self.q_var = self.q_std**2
        self.q_list = self.q_var.tolist()
        self.r_std = float(params.bearing_std_rad)
        self.r_var = self.r_std**2
        self.particle_share = 1.0
        self.p6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # P as (p00, p01, p02, p11, p12, p22)
        self._P_arr: FloatArray | None = None

    @property
    def P(self) -> FloatArray:
        """(3, 3) shared kernel covariance, from the six floats ``p6``."""
        if self._P_arr is None:
            p00, p01, p02, p11, p12, p22 = self.p6
            self._P_arr = np.array((p00, p01, p02, p01, p11, p12, p02, p12, p22)).reshape(3, 3)
        return self._P_arr

    @P.setter
    def P(self, value: FloatArray) -> None:
        a = np.array(value, dtype=np.float64).reshape(3, 3)
        self.p6 = (float(a[0, 0]), float(a[0, 1]), float(a[0, 2]), float(a[1, 1]), float(a[1, 2]), float(a[2, 2]))
        self._P_arr = a

    def predict(self, chord: float, dth: float) -> None:
        """Move the particles along the arc of the step: chord (m) and turn dth (rad)."""
        raise NotImplementedError

    def update(self, zl: list, lm: FloatArray, lml: list) -> FloatArray:
        """Move the particles with the used bearings zl (K' floats) of landmarks lm (K', 2) (lml: the
        same as lists); return log-likelihoods (N,) up to a constant."""
        raise NotImplementedError

    def apply_noise(self) -> None:
        """Draw the process noise predict left pending (none here)."""


class Bootstrap(Proposal):
    """x_i = f(x_i) + q_i, weighted by the bearing likelihood (module docstring)."""

    name = "bootstrap"

    def predict(self, chord: float, dth: float) -> None:
        if self.noise_pending:
            self.apply_noise()
        ps = self.ps
        x, y, th = ps.X
        mid = th + dth / 2.0
        x += chord * np.cos(mid)
        y += chord * np.sin(mid)
        th += dth
        ps.mean_cache = None
        ps.mean_vec = None
        self.noise_pending = True

    def apply_noise(self) -> None:
        if self.noise_pending:
            ps = self.ps
            ps.X += self.q_std[:, None] * self.rng.standard_normal((3, ps.n))
            self.noise_pending = False
            ps.mean_cache = None
            ps.mean_vec = None

    def update(self, zl: list, lm: FloatArray, lml: list) -> FloatArray:
        zv = np.array(zl)
        self.apply_noise()
        x, y, th = self.ps.X
        loglik = np.zeros(self.ps.n)
        for j in range(lm.shape[0]):
            nu = wrap_residuals(zv[j] - np.arctan2(lm[j, 1] - y, lm[j, 0] - x) + th)
            nu *= nu
            loglik -= nu
        loglik *= 0.5 / self.r_var
        return loglik


class Linearized(Bootstrap):
    """The locally linearised optimal proposal (module docstring). With no noise pending (the first
    update, or two updates without a predict) there is no proposal to sample: bootstrap weighting."""

    name = "linearized"

    def update(self, zl: list, lm: FloatArray, lml: list) -> FloatArray:
        if not self.noise_pending:
            return super().update(zl, lm, lml)
        z = np.array(zl)
        kk = lm.shape[0]
        ps = self.ps
        X = ps.X
        th = X[2]
        a, b, ang = self._geometry(lm)
        nu = [wrap_residuals(z[j] - ang[j] + th) for j in range(kk)]
        qx, qy, qt = self.q_var
        q = self.q_std[:, None] * self.rng.standard_normal((3, ps.n))
        r = self.r_std * self.rng.standard_normal((kk, ps.n))
        # S_jl = q_x a_j a_l + q_y b_j b_l + q_t (+ R on the diagonal);  H q = a q0 + b q1 - q2
        S = [[qx * a[j] * a[l] + qy * b[j] * b[l] + qt + (self.r_var if j == l else 0.0) for l in range(kk)]
             for j in range(kk)]
        e = [nu[j] - (a[j] * q[0] + b[j] * q[1] - q[2]) - r[j] for j in range(kk)]
        coef, c_nu, logdet = _solve_small(S, e, nu)
        quad = sum(nu[j] * c_nu[j] for j in range(kk))
        X += q
        X[0] += qx * sum(a[j] * coef[j] for j in range(kk))
        X[1] += qy * sum(b[j] * coef[j] for j in range(kk))
        X[2] -= qt * sum(coef[j] for j in range(kk))
        self.noise_pending = False
        return -0.5 * (quad + logdet)

    def _geometry(self, lm: FloatArray):
        """Per landmark j (lists of (N,) arrays): a_j = dy/r^2, b_j = -dx/r^2 (H row [a, b, -1]) and
        the bearing h_j without the -theta term."""
        x, y, _ = self.ps.X
        a, b, ang = [], [], []
        for j in range(lm.shape[0]):
            dx = lm[j, 0] - x
            dy = lm[j, 1] - y
            r2 = dx * dx
            r2 += dy * dy
            a.append(dy / r2)
            b.append(dx / r2)
            b[-1] *= -1.0
            ang.append(np.arctan2(dy, dx))
        return a, b, ang


def _solve_small(S, e, nu):
    """Per particle, S^-1 e and S^-1 nu for K x K blocks given as nested lists of (N,) arrays;
    closed form for K <= 2, batched numpy otherwise. Returns (S^-1 e, S^-1 nu, log det S)."""
    kk = len(nu)
    if kk == 1:
        s = S[0][0]
        return [e[0] / s], [nu[0] / s], np.log(s)
    if kk == 2:
        s00, s01, s11 = S[0][0], S[0][1], S[1][1]
        det = s00 * s11 - s01 * s01
        ie = [(s11 * e[0] - s01 * e[1]) / det, (s00 * e[1] - s01 * e[0]) / det]
        inu = [(s11 * nu[0] - s01 * nu[1]) / det, (s00 * nu[1] - s01 * nu[0]) / det]
        return ie, inu, np.log(det)
    Sm = np.moveaxis(np.array(S), 2, 0)  # (N, K, K)
    rhs = np.stack((np.array(e).T, np.array(nu).T), axis=2)  # (N, K, 2)
    sol = np.linalg.solve(Sm, rhs)
    return list(sol[:, :, 0].T), list(sol[:, :, 1].T), np.linalg.slogdet(Sm)[1]
