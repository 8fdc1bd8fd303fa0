"""Vectorised particle filter for the leader pose from landmark bearings.

State x = [p_x, p_y, theta] (m, m, rad); model of agents/estimation/leader_model.py:

    x_{k+1} = f(x_k, u_k) + q_k,  q_k ~ N(0, Q),  Q = diag(process_std^2)       (per step)
    z_k     = h(x_k) + r_k,       r_k ~ N(0, R),  R = bearing_std^2 I_K           (K landmarks)

Particles x_i (N of them; ``particles`` is an (N, 3) view of a (3, N) structure-of-arrays store, so
every per-component operation runs on contiguous memory), normalised weights w (N,). Each step:

1. ``predict(v, w, dt_s)``: x_i <- f(x_i, u). For the sampling proposals the process noise is drawn
   when the step's proposal is known: at the next ``update`` (or ``predict``/``estimate``).
2. ``update(z_rad (K,), valid (K,))`` with one of three proposals:

   * ``"bootstrap"``: x_i = f(x_i) + q_i,  w_i *= N(wrap(z - h(x_i)); 0, R).
   * ``"linearized"`` (Doucet, Godsill, Andrieu 2000, optimal proposal with local linearisation):
     per particle m = f(x_i), H = dh/dx(m) (K, 3), S = H Q H^T + R, G = Q H^T S^-1,
     nu = wrap(z - h(m)); sample N(m + G nu, (I - G H) Q) by the perturbed-observation identity
     x = m + q + G (nu - H q - r), q ~ N(0, Q), r ~ N(0, R) (exact for the linearised model, no
     Cholesky per particle), and weight by the predictive likelihood w_i *= N(nu; 0, S).
   * ``"gaussian_sum"`` (default; Gaussian-sum particle filter, Kotecha & Djuric 2003, with a
     shared kernel covariance): particle i is the mean of a kernel N(x_i, P). The prior
     N(m0, P0) is split into particle spread s P0 and kernel (1 - s) P0 (s = ``prior_split``).
     predict: x_i <- f(x_i), P <- F P F^T + Q (F at the weighted mean);
     update: each kernel takes the EKF step with its own H_i, S_i = H_i P H_i^T + R,
     x_i <- x_i + P H_i^T S_i^-1 nu_i, w_i *= N(nu_i; 0, S_i); P <- P - P H^T S^-1 H P at the weighted mean.
     Mean = sum w_i x_i (circular for theta); covariance = P + sum w_i (x_i - mean)(x_i - mean)^T.
     Why: with process noise this small (0.005 per step) against a posterior spread of ~0.15 m, a
     sampling PF needs ~(0.15 / 0.005)^2 = 900 steps to re-diversify, and its weighted cloud
     random-walks in the weakly observed (range) direction: 500 bootstrap particles end 1.2-1.3x
     above the bound with a cloud too narrow. The kernels carry that near-Gaussian part exactly;
     the particles keep the non-Gaussian part (the spread of kernel means, resampled).

3. N_eff = 1 / sum(w^2); if N_eff < ratio N, systematic resampling (resampling.py), then
   (``preserve_moments``, default on) the resampled cloud is mapped affinely back onto the weighted
   mean and covariance it was drawn from (x <- mu + L_pre L_post^-1 (x - m)), which undoes the
   resampling's loss of spread; optionally (``jitter_bandwidth`` h > 0) a regularised-PF kernel
   with Liu-West shrinkage, x <- mu + a (x - mu) + h L eps, a = sqrt(1 - h^2), L L^T = cov.

``estimate()`` returns (mean (3,), cov (3, 3)): weighted mean with the circular mean of theta, and
the weighted covariance of residuals wrapped about it. Particle headings are kept unwrapped between
resamples (only residuals and read-outs wrap). K = 0 landmarks (or no valid bearing): prediction
only. Randomness comes only from the `rng` passed in; a seeded filter repeats bit for bit.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from agents.estimation.leader_model import check_shape, wrap
from agents.estimation.resampling import systematic_resample
from protocol.scenario import PFParams

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

__all__ = ["BearingParticleFilter"]

Proposal = Literal["bootstrap", "linearized", "gaussian_sum"]

_TWO_PI = 2.0 * math.pi


def _wrap_fast(a: FloatArray) -> FloatArray:
    """Wrap residuals to [-pi, pi] with one rint (cheaper than a float modulo); in place."""
    a -= _TWO_PI * np.rint(a * (1.0 / _TWO_PI))
    return a


class BearingParticleFilter:
    """Particle filter over the leader pose x = [p_x, p_y, theta] (m, m, rad) from K bearings.

    Args:
        params: PFParams (n_particles, process_std per step, bearing_std_rad, resample_ess_ratio,
            init_mean, init_std). Initial particles ~ N(init_mean, diag(init_std^2)), equal weights
            (for "gaussian_sum", the spread part of that prior; see module docstring).
        landmarks_xy: (K, 2) landmark positions (m); K = 0 gives a prediction-only filter.
        rng: the filter's own generator (scenario.rng('agent', robot_id)).
        n_particles: overrides params.n_particles.
        proposal: "gaussian_sum" (default), "linearized" or "bootstrap".
        jitter_bandwidth: regularisation bandwidth h in [0, 1) after each resample; 0 = off.
        preserve_moments: restore the weighted mean/covariance after each resample.
        prior_split: share s in (0, 1] of the prior covariance carried by the particle spread
            ("gaussian_sum" only; the kernels carry 1 - s).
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
        if not 0.0 <= jitter_bandwidth < 1.0:
            raise ValueError(f"jitter_bandwidth must be in [0, 1), got {jitter_bandwidth}")
        if not 0.0 < prior_split <= 1.0:
            raise ValueError(f"prior_split must be in (0, 1], got {prior_split}")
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
        self._Q = np.diag(self.q_var)
        self.r_std = float(params.bearing_std_rad)
        self.r_var = self.r_std**2
        self.ess_ratio = float(params.resample_ess_ratio)
        mean0 = np.asarray(params.init_mean, dtype=np.float64)
        std0 = np.asarray(params.init_std, dtype=np.float64)
        split = prior_split if proposal == "gaussian_sum" else 1.0
        self.P: FloatArray = np.diag((1.0 - split) * std0**2)  # shared kernel covariance (0 unless GS)
        x0 = mean0 + math.sqrt(split) * std0 * rng.standard_normal((self.n, 3))
        x0[:, 2] = wrap(x0[:, 2])
        self._X: FloatArray = np.ascontiguousarray(x0.T)  # (3, N)
        self.weights: FloatArray = np.full(self.n, 1.0 / self.n)
        self._logw: FloatArray = np.zeros(self.n)  # log weights up to a constant
        self._noise_pending = False
        self._mean_cache: FloatArray | None = None
        self.n_eff: float = float(self.n)
        self.resample_count = 0

    # ---- particles as (N, 3) ----------------------------------------------------------------------
    @property
    def particles(self) -> FloatArray:
        """(N, 3) view of the particle states [p_x, p_y, theta] (theta possibly unwrapped)."""
        return self._X.T

    @particles.setter
    def particles(self, value: FloatArray) -> None:
        self._X = np.ascontiguousarray(check_shape("particles", value, (self.n, 3)).T)
        self._mean_cache = None

    # ---- steps ------------------------------------------------------------------------------------
    def predict(self, v: float, w: float, dt_s: float) -> None:
        """Propagate every particle through f over dt with input (v m/s, w rad/s)."""
        if not (math.isfinite(v) and math.isfinite(w) and dt_s > 0):
            raise ValueError(f"predict needs finite v, w and dt_s > 0, got v={v}, w={w}, dt_s={dt_s}")
        self._apply_pending_noise()
        dth = w * dt_s
        gs = self.proposal == "gaussian_sum"
        chord = v * dt_s if abs(dth) < 1e-9 else 2.0 * v / w * math.sin(dth / 2.0)
        if gs:
            mean = self._mean()
            mid0 = mean[2] + dth / 2.0
            F = np.array([[1.0, 0.0, -chord * math.sin(mid0)], [0.0, 1.0, chord * math.cos(mid0)], [0.0, 0.0, 1.0]])
            self.P = F @ self.P @ F.T + self._Q
        x, y, th = self._X
        mid = th + dth / 2.0
        x += chord * np.cos(mid)
        y += chord * np.sin(mid)
        th += dth
        # Every heading turns by the same dth, so the circular mean does too (no sin/cos pass).
        self._mean_cache = (np.array([self.weights @ x, self.weights @ y, wrap(mean[2] + dth)]) if gs else None)
        self._noise_pending = not gs

    def update(self, z_rad: FloatArray, valid: BoolArray | None = None) -> None:
        """Weight (and, for "linearized"/"gaussian_sum", move) particles with bearings z (K,) rad.

        `valid` (K,) bool marks which bearings were seen; invalid or non-finite entries are ignored.
        No usable bearing: only the pending process noise is applied.
        """
        z = np.asarray(z_rad, dtype=np.float64)
        if z.shape != (self.k,):
            raise ValueError(f"z_rad must have shape ({self.k},), got {z.shape}")
        if valid is None:
            mask = np.isfinite(z)
        else:
            mask = np.asarray(valid, dtype=bool)
            if mask.shape != (self.k,):
                raise ValueError(f"valid must have shape ({self.k},), got {mask.shape}")
            mask = mask & np.isfinite(z)  # a non-finite bearing is never used
        if not mask.any():
            self._apply_pending_noise()
            return
        if mask.all():
            lm, zv = self.landmarks_xy, z
        else:
            lm, zv = self.landmarks_xy[mask], z[mask]
        if self.proposal == "gaussian_sum":
            loglik = self._kernel_update(zv, lm)
        elif self.proposal == "linearized" and self._noise_pending:
            loglik = self._linearized_move(zv, lm)
        else:
            self._apply_pending_noise()
            x, y, th = self._X
            loglik = np.zeros(self.n)
            for j in range(lm.shape[0]):
                nu = _wrap_fast(zv[j] - np.arctan2(lm[j, 1] - y, lm[j, 0] - x) + th)
                nu *= nu
                loglik -= nu
            loglik *= 0.5 / self.r_var
        self._mean_cache = None
        logw = self._logw
        logw += loglik
        logw -= logw.max()
        w = np.exp(logw)
        total = w.sum()
        w /= total
        logw -= math.log(total)
        self.weights = w
        self.n_eff = float(1.0 / np.dot(w, w))
        if self.n_eff < self.ess_ratio * self.n:
            self._resample()

    def _apply_pending_noise(self) -> None:
        if self._noise_pending:
            self._X += self.q_std[:, None] * self.rng.standard_normal((3, self.n))
            self._noise_pending = False
            self._mean_cache = None

    def _geometry(self, lm: FloatArray):
        """Per landmark j (lists of (N,) arrays): a_j = dy/r^2, b_j = -dx/r^2 (H row [a, b, -1]) and
        the bearing h_j without the -theta term."""
        x, y, _ = self._X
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

    def _linearized_move(self, z: FloatArray, lm: FloatArray) -> FloatArray:
        """Sample the locally linearised optimal proposal; return log predictive likelihoods (N,)."""
        kk = lm.shape[0]
        th = self._X[2]
        a, b, ang = self._geometry(lm)
        nu = [_wrap_fast(z[j] - ang[j] + th) for j in range(kk)]
        qx, qy, qt = self.q_var
        q = self.q_std[:, None] * self.rng.standard_normal((3, self.n))
        r = self.r_std * self.rng.standard_normal((kk, self.n))
        # S_jl = q_x a_j a_l + q_y b_j b_l + q_t (+ R on the diagonal);  H q = a q0 + b q1 - q2
        S = [[qx * a[j] * a[l] + qy * b[j] * b[l] + qt + (self.r_var if j == l else 0.0) for l in range(kk)]
             for j in range(kk)]
        e = [nu[j] - (a[j] * q[0] + b[j] * q[1] - q[2]) - r[j] for j in range(kk)]
        coef, c_nu, logdet = self._solve_small(S, e, nu)
        quad = sum(nu[j] * c_nu[j] for j in range(kk))
        X = self._X
        X += q
        X[0] += qx * sum(a[j] * coef[j] for j in range(kk))
        X[1] += qy * sum(b[j] * coef[j] for j in range(kk))
        X[2] -= qt * sum(coef[j] for j in range(kk))
        self._noise_pending = False
        return -0.5 * (quad + logdet)

    @staticmethod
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

    def _kernel_update(self, z: FloatArray, lm: FloatArray) -> FloatArray:
        """Gaussian-sum update: EKF step of every kernel mean with the shared P.

        Per particle i and landmark j: h_ij = [a, b, -1], (P h^T)_ij = hp_ij (3 components),
        S_i = [hp_ij . h_il] + R, x_i += sum_j hp_ij (S_i^-1 nu_i)_j. Returns log N(nu_i; 0, S_i).
        """
        kk = lm.shape[0]
        mean_prior = self._mean()
        X = self._X
        P = self.P
        # (K, N) geometry for all landmarks at once
        dx = lm[:, 0:1] - X[0]
        dy = lm[:, 1:2] - X[1]
        r2 = dx * dx + dy * dy
        nu = _wrap_fast(z[:, None] - np.arctan2(dy, dx) + X[2])
        ab = np.stack((dy / r2, -dx / r2))  # (2, K, N): H_ij = [a, b, -1]
        # hp[j, c, i] = (P H_ij^T)_c = P[c,0] a + P[c,1] b - P[c,2]      -> (K, 3, N)
        hp = np.matmul(P[:, :2][None], ab.transpose(1, 0, 2)) - P[:, 2][None, :, None]
        if kk == 2:  # the common case, on contiguous (N,) rows only
            a0, a1, b0, b1 = ab[0, 0], ab[0, 1], ab[1, 0], ab[1, 1]
            h0, h1 = hp[0], hp[1]
            s00 = h0[0] * a0 + h0[1] * b0 - h0[2] + self.r_var
            s11 = h1[0] * a1 + h1[1] * b1 - h1[2] + self.r_var
            s01 = h0[0] * a1 + h0[1] * b1 - h0[2]
            det = s00 * s11 - s01 * s01
            inv = 1.0 / det
            nu0, nu1 = nu[0], nu[1]
            c0 = (s11 * nu0 - s01 * nu1) * inv
            c1 = (s00 * nu1 - s01 * nu0) * inv
            X += h0 * c0 + h1 * c1
            self._shared_update(mean_prior, lm)
            return -0.5 * (nu0 * c0 + nu1 * c1 + np.log(det))
        # S[j, l, i] = hp_j . h_l                                          -> (K, K, N)
        S = hp[:, None, 0] * ab[0][None] + hp[:, None, 1] * ab[1][None] - hp[:, None, 2]
        S[np.arange(kk), np.arange(kk)] += self.r_var
        if kk == 1:
            c_nu = nu / S[0]
            logdet = np.log(S[0, 0])
        else:
            Sm = np.moveaxis(S, 2, 0)
            c_nu = np.linalg.solve(Sm, nu.T[:, :, None])[:, :, 0].T
            logdet = np.linalg.slogdet(Sm)[1]
        quad = np.einsum("kn,kn->n", nu, c_nu)
        X += np.einsum("kcn,kn->cn", hp, c_nu)
        self._shared_update(mean_prior, lm)
        return -0.5 * (quad + logdet)

    def _shared_update(self, mean_prior: FloatArray, lm: FloatArray) -> None:
        """Shared kernel covariance: EKF update at the weighted mean, P <- P - P H^T S^-1 H P."""
        P = self.P
        kk = lm.shape[0]
        d = lm - mean_prior[:2]
        r2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]
        Hm = np.empty((kk, 3))
        Hm[:, 0] = d[:, 1] / r2
        Hm[:, 1] = -d[:, 0] / r2
        Hm[:, 2] = -1.0
        PHt = P @ Hm.T
        Sm = Hm @ PHt
        Sm.flat[:: kk + 1] += self.r_var
        if kk == 1:
            Si = 1.0 / Sm
        elif kk == 2:
            d = Sm[0, 0] * Sm[1, 1] - Sm[0, 1] * Sm[1, 0]
            Si = np.array([[Sm[1, 1], -Sm[0, 1]], [-Sm[1, 0], Sm[0, 0]]]) / d
        else:
            Si = np.linalg.inv(Sm)
        Pn = P - PHt @ Si @ PHt.T
        self.P = 0.5 * (Pn + Pn.T)

    def _resample(self) -> None:
        """Systematic resampling, then (optionally) moment restoration and kernel jitter."""
        restore = self.preserve_moments or self.jitter_bandwidth > 0.0
        if restore:
            mean_pre, cov_pre = self._moments()
        idx = systematic_resample(self.weights, self.rng)
        self._X = self._X[:, idx]
        self.weights = np.full(self.n, 1.0 / self.n)
        self._logw = np.zeros(self.n)
        self.resample_count += 1
        self._mean_cache = None
        X = self._X
        X[2] = wrap(X[2])
        if not restore:
            return
        try:
            L_pre = np.linalg.cholesky(cov_pre)
        except np.linalg.LinAlgError:
            return
        if self.preserve_moments:
            # Undo the resampling's loss of spread ("genetic drift"): map the resampled cloud's sample
            # mean/cov onto the weighted mean/cov it was drawn from: x <- mu + L_pre L_post^-1 (x - m).
            mean_post, cov_post = self._moments()
            try:
                L_post = np.linalg.cholesky(cov_post)
            except np.linalg.LinAlgError:
                L_post = None
            if L_post is not None:
                d = X - mean_post[:, None]
                d[2] = wrap(d[2])
                X = mean_pre[:, None] + (L_pre @ np.linalg.inv(L_post)) @ d
        h = self.jitter_bandwidth
        if h > 0.0:
            d = X - mean_pre[:, None]
            d[2] = wrap(d[2])
            X = mean_pre[:, None] + math.sqrt(1.0 - h * h) * d + h * (L_pre @ self.rng.standard_normal((3, self.n)))
        X[2] = wrap(X[2])
        self._X = np.ascontiguousarray(X)
        self._mean_cache = None

    # ---- read-out ---------------------------------------------------------------------------------
    def _mean(self) -> FloatArray:
        if self._mean_cache is None:
            w, X = self.weights, self._X
            self._mean_cache = np.array([w @ X[0], w @ X[1], wrap(math.atan2(w @ np.sin(X[2]), w @ np.cos(X[2])))])
        return self._mean_cache

    def _moments(self) -> tuple[FloatArray, FloatArray]:
        mean = self._mean().copy()
        d = self._X - mean[:, None]
        d[2] = wrap(d[2])
        cov = (d * self.weights) @ d.T
        return mean, cov

    def estimate(self) -> tuple[FloatArray, FloatArray]:
        """(mean (3,), cov (3, 3)): weighted mean with circular mean of theta; wrapped residuals;
        for "gaussian_sum" the kernel covariance P is added to the spread of the kernel means."""
        self._apply_pending_noise()
        mean, cov = self._moments()
        return mean, cov + self.P
