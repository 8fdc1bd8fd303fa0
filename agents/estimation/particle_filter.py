"""Vectorised particle filter for the leader pose from landmark bearings.

State x = [p_x, p_y, theta] (m, m, rad); model of agents/estimation/leader_model.py:

    x_{k+1} = f(x_k, u_k) + q_k,  q_k ~ N(0, Q),  Q = diag(process_std^2)       (per step)
    z_k     = h(x_k) + r_k,       r_k ~ N(0, R),  R = bearing_std^2 I_K           (K landmarks)

Particles X (N, 3), normalised weights w (N,). Each step:

1. ``predict(v, w, dt_s)``: X <- f(X, u). The process noise is drawn when the step's proposal is
   known: at the next ``update`` (or at the next ``predict``/``estimate`` if no update came).
2. ``update(z_rad (K,), valid (K,))`` with the chosen proposal q(x_k | x_{k-1}, z_k):

   * ``"bootstrap"``: x_k = f(x_{k-1}) + q_k,  w *= N(wrap(z - h(x_k)); 0, R).
   * ``"linearized"`` (default; Doucet, Godsill, Andrieu 2000, "optimal proposal with local
     linearisation"): per particle, m = f(x_{k-1}), H = dh/dx(m) (K, 3), S = H Q H^T + R,
     G = Q H^T S^{-1}, nu = wrap(z - h(m)). Sample from N(m + G nu, (I - G H) Q) by the
     perturbed-observation identity x = m + q + G (nu - H q - r), q ~ N(0, Q), r ~ N(0, R)
     (exact for the linearised model, no Cholesky per particle), and weight by the predictive
     likelihood  w *= N(nu; 0, S)  (Eq. 22-24 of that paper).

3. N_eff = 1 / sum(w^2); if N_eff < ratio N, systematic resampling (resampling.py). After a resample
   the particles can be regularised (``jitter_bandwidth`` h > 0, Musso-Oudjane-Le Gland regularised
   PF with Liu-West shrinkage so the cloud keeps its mean and covariance):
   x_i <- a x_i + (1 - a) xbar + h L eps_i,  a = sqrt(1 - h^2),  L L^T = cov(X),  eps ~ N(0, I).

``estimate()`` returns the weighted mean (theta: circular mean) and the weighted covariance with the
theta residuals wrapped about that mean.  With K = 0 landmarks (or no valid bearing) the filter only
predicts.  Randomness comes only from the `rng` passed in; a seeded filter repeats bit for bit.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from agents.estimation.leader_model import bearing_jacobian, check_shape, motion_jacobian, step_many, wrap
from agents.estimation.resampling import systematic_resample
from protocol.scenario import PFParams

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = ["BearingParticleFilter"]

_TWO_PI = 2.0 * math.pi


def _wrap_fast(a: FloatArray) -> FloatArray:
    """Wrap residuals to [-pi, pi] with one rint (cheaper than a float modulo)."""
    return a - _TWO_PI * np.rint(a * (1.0 / _TWO_PI))

Proposal = Literal["bootstrap", "linearized", "gaussian_sum"]


class BearingParticleFilter:
    """Particle filter over the leader pose x = [p_x, p_y, theta] (m, m, rad) from K bearings.

    Args:
        params: PFParams (n_particles, process_std per step, bearing_std_rad, resample_ess_ratio,
            init_mean, init_std). Initial particles ~ N(init_mean, diag(init_std^2)), equal weights.
        landmarks_xy: (K, 2) landmark positions (m); K = 0 gives a prediction-only filter.
        rng: the filter's own generator (scenario.rng('agent', robot_id)).
        n_particles: overrides params.n_particles.
        proposal: "linearized" (default) or "bootstrap" (see module docstring).
        jitter_bandwidth: regularisation bandwidth h in [0, 1) applied after each resample; 0 = off.
    """

    def __init__(
        self,
        params: PFParams,
        landmarks_xy: FloatArray,
        rng: np.random.Generator,
        *,
        n_particles: int | None = None,
        proposal: Proposal = "gaussian_sum",
        jitter_bandwidth: float = 0.0,
        preserve_moments: bool = True,
        prior_split: float = 0.5,
    ) -> None:
        lm = np.asarray(landmarks_xy, dtype=np.float64)
        self.landmarks_xy = check_shape("landmarks_xy", lm.reshape(0, 2) if lm.size == 0 else lm, (None, 2))
        if proposal not in ("bootstrap", "linearized", "gaussian_sum"):
            raise ValueError(f"proposal must be 'bootstrap', 'linearized' or 'gaussian_sum', got {proposal!r}")
        if not 0.0 < prior_split <= 1.0:
            raise ValueError(f"prior_split must be in (0, 1], got {prior_split}")
        if not 0.0 <= jitter_bandwidth < 1.0:
            raise ValueError(f"jitter_bandwidth must be in [0, 1), got {jitter_bandwidth}")
        self.n = int(params.n_particles if n_particles is None else n_particles)
        if self.n < 1:
            raise ValueError(f"n_particles must be >= 1, got {self.n}")
        self.k = self.landmarks_xy.shape[0]
        self.rng = rng
        self.proposal: Proposal = proposal
        self.jitter_bandwidth = float(jitter_bandwidth)
        self.preserve_moments = bool(preserve_moments)
        self.q_std = np.asarray(params.process_std, dtype=np.float64)
        self.q_var = self.q_std**2
        self.r_std = float(params.bearing_std_rad)
        self.r_var = self.r_std**2
        self.ess_ratio = float(params.resample_ess_ratio)
        mean0 = np.asarray(params.init_mean, dtype=np.float64)
        std0 = np.asarray(params.init_std, dtype=np.float64)
        # Gaussian-sum mode: each particle is the mean of a kernel N(x_i, P) with one shared P; the
        # prior N(m0, P0) is split into particle spread prior_split * P0 plus kernel (1 - split) P0.
        split = prior_split if proposal == "gaussian_sum" else 1.0
        self.P: FloatArray = np.diag((1.0 - split) * std0**2)
        self.particles: FloatArray = mean0 + math.sqrt(split) * std0 * rng.standard_normal((self.n, 3))
        self.particles[:, 2] = wrap(self.particles[:, 2])
        self.weights: FloatArray = np.full(self.n, 1.0 / self.n)
        self._logw: FloatArray = np.zeros(self.n)  # log weights up to a constant (max 0 after update)
        self._noise_pending = False
        self.n_eff: float = float(self.n)
        self.resample_count = 0

    # ---- steps ----------------------------------------------------------------------------------
    def predict(self, v: float, w: float, dt_s: float) -> None:
        """Propagate every particle through f over dt with input (v m/s, w rad/s)."""
        if not (math.isfinite(v) and math.isfinite(w) and dt_s > 0):
            raise ValueError(f"predict needs finite v, w and dt_s > 0, got v={v}, w={w}, dt_s={dt_s}")
        self._apply_pending_noise()
        if self.proposal == "gaussian_sum":
            F = motion_jacobian(self._mean(self.particles, self.weights), v, w, dt_s)
            self.P = F @ self.P @ F.T + np.diag(self.q_var)
        # f(x, u) in place; headings are left unwrapped here (every later use wraps them).
        x = self.particles
        dth = w * dt_s
        chord = v * dt_s if abs(dth) < 1e-9 else 2.0 * v / w * math.sin(dth / 2.0)
        mid = x[:, 2] + dth / 2.0
        x[:, 0] += chord * np.cos(mid)
        x[:, 1] += chord * np.sin(mid)
        x[:, 2] += dth
        self._noise_pending = self.proposal != "gaussian_sum"

    def update(self, z_rad: FloatArray, valid: BoolArray | None = None) -> None:
        """Weight (and, for the linearised proposal, move) particles with bearings z (K,) rad.

        `valid` (K,) bool marks which bearings were seen; invalid entries are ignored (their z may be
        anything, NaN included). No valid bearing: only the pending process noise is applied.
        """
        z = np.asarray(z_rad, dtype=np.float64)
        if z.shape != (self.k,):
            raise ValueError(f"z_rad must have shape ({self.k},), got {z.shape}")
        if valid is None:
            mask = np.ones(self.k, dtype=bool)
        else:
            mask = np.asarray(valid, dtype=bool)
            if mask.shape != (self.k,):
                raise ValueError(f"valid must have shape ({self.k},), got {mask.shape}")
        if not mask.any():
            self._apply_pending_noise()
            return
        lm = self.landmarks_xy[mask]
        zv = z[mask]
        if self.proposal == "gaussian_sum":
            loglik = self._kernel_update(zv, lm)
        elif self.proposal == "linearized" and self._noise_pending:
            loglik = self._linearized_move(zv, lm)
        else:
            self._apply_pending_noise()
            pred = np.arctan2(lm[None, :, 1] - self.particles[:, 1:2], lm[None, :, 0] - self.particles[:, 0:1])
            nu = _wrap_fast(zv[None, :] - pred + self.particles[:, 2:3])
            loglik = (-0.5 / self.r_var) * np.einsum("ij,ij->i", nu, nu)
        logw = self._logw + loglik
        logw -= logw.max()
        w = np.exp(logw)
        total = w.sum()
        w /= total
        logw -= math.log(total)
        self._logw = logw
        self.weights = w
        self.n_eff = float(1.0 / np.dot(w, w))
        if self.n_eff < self.ess_ratio * self.n:
            self._resample()

    def _apply_pending_noise(self) -> None:
        if self._noise_pending:
            self.particles += self.q_std * self.rng.standard_normal((self.n, 3))
            self._noise_pending = False

    def _linearized_move(self, z: FloatArray, lm: FloatArray) -> FloatArray:
        """Sample the locally linearised optimal proposal; return log predictive likelihoods (N,)."""
        m = self.particles
        kk = lm.shape[0]
        dx = lm[None, :, 0] - m[:, 0:1]  # (N, K)
        dy = lm[None, :, 1] - m[:, 1:2]
        r2 = dx * dx + dy * dy
        nu = _wrap_fast(z[None, :] - np.arctan2(dy, dx) + m[:, 2:3])  # (N, K)
        # H rows [dy/r2, -dx/r2, -1];  HQ = H * q  (N, K, 3)
        hx, hy = dy / r2, -dx / r2
        qx, qy, qt = self.q_var
        hqx, hqy = hx * qx, hy * qy
        # S = H Q H^T + R  (N, K, K)
        S = (hqx[:, :, None] * hx[:, None, :] + hqy[:, :, None] * hy[:, None, :] + qt)
        S[:, np.arange(kk), np.arange(kk)] += self.r_var
        eps = self.rng.standard_normal((self.n, 3))
        q = eps * self.q_std
        r = self.rng.standard_normal((self.n, kk)) * self.r_std
        hq = hx * q[:, 0:1] + hy * q[:, 1:2] - q[:, 2:3]  # H q  (N, K)
        if kk == 1:
            s = S[:, 0, 0]
            a = (nu[:, 0] - hq[:, 0] - r[:, 0]) / s  # S^-1 (nu - H q - r)
            b = nu[:, 0] / s
            quad = nu[:, 0] * b
            logdet = np.log(s)
            coef = a[:, None]
        elif kk == 2:
            s00, s01, s11 = S[:, 0, 0], S[:, 0, 1], S[:, 1, 1]
            det = s00 * s11 - s01 * s01
            e0, e1 = nu[:, 0] - hq[:, 0] - r[:, 0], nu[:, 1] - hq[:, 1] - r[:, 1]
            coef = np.stack(((s11 * e0 - s01 * e1) / det, (s00 * e1 - s01 * e0) / det), axis=1)
            b0 = (s11 * nu[:, 0] - s01 * nu[:, 1]) / det
            b1 = (s00 * nu[:, 1] - s01 * nu[:, 0]) / det
            quad = nu[:, 0] * b0 + nu[:, 1] * b1
            logdet = np.log(det)
        else:
            inn = nu - hq - r
            coef = np.linalg.solve(S, inn[:, :, None])[:, :, 0]
            b = np.linalg.solve(S, nu[:, :, None])[:, :, 0]
            quad = np.einsum("ij,ij->i", nu, b)
            logdet = np.linalg.slogdet(S)[1]
        # x = m + q + Q H^T coef
        m[:, 0] += q[:, 0] + qx * np.einsum("ij,ij->i", hx, coef)
        m[:, 1] += q[:, 1] + qy * np.einsum("ij,ij->i", hy, coef)
        m[:, 2] += q[:, 2] - qt * coef.sum(axis=1)
        self._noise_pending = False
        return -0.5 * (quad + logdet)

    def _kernel_update(self, z: FloatArray, lm: FloatArray) -> FloatArray:
        """Gaussian-sum update: EKF step of every kernel mean with the shared P; returns log N(nu; 0, S_i).

        Per particle i and landmark k: h_ik = [a, b, -1] (a = dy/r^2, b = -dx/r^2), (P h^T)_ik = hp,
        S_i = [hp_ik . h_ij] + R, x_i += sum_k hp_ik (S_i^-1 nu_i)_k. Written element-wise (no einsum).
        """
        m = self.particles
        kk = lm.shape[0]
        mean_prior = self._mean(m, self.weights)
        dx = lm[None, :, 0] - m[:, 0:1]
        dy = lm[None, :, 1] - m[:, 1:2]
        r2 = dx * dx + dy * dy
        nu = _wrap_fast(z[None, :] - np.arctan2(dy, dx) + m[:, 2:3])  # (N, K)
        a, b = dy / r2, -dx / r2
        P = self.P
        hp0 = a * P[0, 0] + b * P[1, 0] - P[2, 0]
        hp1 = a * P[0, 1] + b * P[1, 1] - P[2, 1]
        hp2 = a * P[0, 2] + b * P[1, 2] - P[2, 2]
        if kk == 1:
            s = hp0[:, 0] * a[:, 0] + hp1[:, 0] * b[:, 0] - hp2[:, 0] + self.r_var
            c = (nu[:, 0] / s)[:, None]
            quad = nu[:, 0] * c[:, 0]
            logdet = np.log(s)
        elif kk == 2:
            s00 = hp0[:, 0] * a[:, 0] + hp1[:, 0] * b[:, 0] - hp2[:, 0] + self.r_var
            s11 = hp0[:, 1] * a[:, 1] + hp1[:, 1] * b[:, 1] - hp2[:, 1] + self.r_var
            s01 = hp0[:, 0] * a[:, 1] + hp1[:, 0] * b[:, 1] - hp2[:, 0]
            det = s00 * s11 - s01 * s01
            c = np.empty_like(nu)
            c[:, 0] = (s11 * nu[:, 0] - s01 * nu[:, 1]) / det
            c[:, 1] = (s00 * nu[:, 1] - s01 * nu[:, 0]) / det
            quad = nu[:, 0] * c[:, 0] + nu[:, 1] * c[:, 1]
            logdet = np.log(det)
        else:
            S = hp0[:, :, None] * a[:, None, :] + hp1[:, :, None] * b[:, None, :] - hp2[:, :, None]
            S[:, np.arange(kk), np.arange(kk)] += self.r_var
            c = np.linalg.solve(S, nu[:, :, None])[:, :, 0]
            quad = np.einsum("nk,nk->n", nu, c)
            logdet = np.linalg.slogdet(S)[1]
        m[:, 0] += (hp0 * c).sum(axis=1)
        m[:, 1] += (hp1 * c).sum(axis=1)
        m[:, 2] += (hp2 * c).sum(axis=1)
        Hm = bearing_jacobian(mean_prior, lm)
        Sm = Hm @ P @ Hm.T + self.r_var * np.eye(kk)
        G = np.linalg.solve(Sm, Hm @ P).T
        IKH = np.eye(3) - G @ Hm
        self.P = IKH @ P @ IKH.T + self.r_var * (G @ G.T)
        return -0.5 * (quad + logdet)

    def _resample(self) -> None:
        """Systematic resampling, then (optionally) moment restoration and kernel jitter."""
        if self.preserve_moments or self.jitter_bandwidth > 0.0:
            mean_pre, cov_pre = self._moments(self.particles, self.weights)
        idx = systematic_resample(self.weights, self.rng)
        self.particles = self.particles[idx]
        self.weights = np.full(self.n, 1.0 / self.n)
        self._logw = np.zeros(self.n)
        self.resample_count += 1
        if not (self.preserve_moments or self.jitter_bandwidth > 0.0):
            self.particles[:, 2] = wrap(self.particles[:, 2])
            return
        try:
            L_pre = np.linalg.cholesky(cov_pre)
        except np.linalg.LinAlgError:
            self.particles[:, 2] = wrap(self.particles[:, 2])
            return
        if self.preserve_moments:
            # Undo the resampling's loss of spread ("genetic drift"): map the resampled cloud's sample
            # mean/cov onto the weighted mean/cov it was drawn from. x <- mu + (x - m) (L_pre L_post^-1)^T
            mean_post, cov_post = self._moments(self.particles, self.weights)
            try:
                L_post = np.linalg.cholesky(cov_post)
            except np.linalg.LinAlgError:
                L_post = None
            if L_post is not None:
                A = L_pre @ np.linalg.inv(L_post)
                d = self.particles - mean_post
                d[:, 2] = wrap(d[:, 2])
                self.particles = mean_pre + d @ A.T
        h = self.jitter_bandwidth
        if h > 0.0:
            a = math.sqrt(1.0 - h * h)
            d = self.particles - mean_pre
            d[:, 2] = wrap(d[:, 2])
            self.particles = mean_pre + a * d + h * (self.rng.standard_normal((self.n, 3)) @ L_pre.T)
        self.particles[:, 2] = wrap(self.particles[:, 2])

    # ---- read-out -------------------------------------------------------------------------------
    @staticmethod
    def _mean(x: FloatArray, w: FloatArray) -> FloatArray:
        s, c = w @ np.sin(x[:, 2]), w @ np.cos(x[:, 2])
        xy = w @ x[:, :2]
        return np.array([xy[0], xy[1], math.atan2(s, c)])

    @staticmethod
    def _moments(x: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray]:
        mean = np.empty(3)
        mean[:2] = w @ x[:, :2]
        mean[2] = wrap(math.atan2(w @ np.sin(x[:, 2]), w @ np.cos(x[:, 2])))
        d = x - mean
        d[:, 2] = wrap(d[:, 2])
        cov = (d * w[:, None]).T @ d
        return mean, cov

    def estimate(self) -> tuple[FloatArray, FloatArray]:
        """(mean (3,), cov (3, 3)): weighted mean with circular mean of theta; wrapped residuals."""
        self._apply_pending_noise()
        mean, cov = self._moments(self.particles, self.weights)
        return mean, cov + self.P
