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
        self._q_list = self.q_var.tolist()
        self.r_std = float(params.bearing_std_rad)
        self.r_var = self.r_std**2
        self.ess_ratio = float(params.resample_ess_ratio)
        mean0 = np.asarray(params.init_mean, dtype=np.float64)
        std0 = np.asarray(params.init_std, dtype=np.float64)
        split = prior_split if proposal == "gaussian_sum" else 1.0
        self._P_arr: FloatArray | None = None
        self.P = np.diag((1.0 - split) * std0**2)  # shared kernel covariance (0 unless GS)
        x0 = mean0 + math.sqrt(split) * std0 * rng.standard_normal((self.n, 3))
        x0[:, 2] = wrap(x0[:, 2])
        self._X: FloatArray = np.ascontiguousarray(x0.T)  # (3, N)
        self.weights: FloatArray = np.full(self.n, 1.0 / self.n)
        self._logw: FloatArray = np.zeros(self.n)  # log weights up to a constant
        self._noise_pending = False
        self._mean_cache: FloatArray | None = None
        self.n_eff: float = float(self.n)
        self.resample_count = 0
        self._pred_buf: FloatArray | None = None  # work arrays, allocated once (see _work)
        self._bufs: dict = {}
        self._lmT = np.ascontiguousarray(self.landmarks_xy.T)[:, :, None]  # (2, K, 1)

    # ---- shared kernel covariance: six floats, a (3, 3) array on demand ----------------------------
    @property
    def P(self) -> FloatArray:
        """(3, 3) shared kernel covariance ("gaussian_sum"; zeros otherwise)."""
        if self._P_arr is None:
            p00, p01, p02, p11, p12, p22 = self._p6
            self._P_arr = np.array([[p00, p01, p02], [p01, p11, p12], [p02, p12, p22]])
        return self._P_arr

    @P.setter
    def P(self, value: FloatArray) -> None:
        a = np.array(value, dtype=np.float64).reshape(3, 3)
        self._p6 = (float(a[0, 0]), float(a[0, 1]), float(a[0, 2]), float(a[1, 1]), float(a[1, 2]), float(a[2, 2]))
        self._P_arr = a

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
        chord = v * dt_s if abs(dth) < 1e-9 else 2.0 * v / w * math.sin(dth / 2.0)
        X = self._X
        if self.proposal != "gaussian_sum":
            x, y, th = X
            mid = th + dth / 2.0
            x += chord * np.cos(mid)
            y += chord * np.sin(mid)
            th += dth
            self._mean_cache = None
            self._noise_pending = True
            return
        n = self.n
        buf = self._pred_buf
        if buf is None or buf.shape[1] != n:
            buf = self._pred_buf = np.empty((3, n))
        mid, cs = buf[0], buf[1:]
        np.add(X[2], 0.5 * dth, out=mid)
        np.cos(mid, out=cs[0])
        np.sin(mid, out=cs[1])
        # sum w cos(mid), sum w sin(mid): the circular mean of the headings turned by dth/2, i.e. the
        # arc's mid-heading at the weighted mean (F's linearisation point), without a sin/cos pass.
        cm, sm = (cs @ self.weights).tolist()
        nrm = math.hypot(cm, sm)
        if nrm > 0.0:
            cmid, smid = cm / nrm, sm / nrm
        else:
            cmid, smid = 1.0, 0.0
        cs *= chord
        X[:2] += cs
        X[2] += dth
        # P <- F P F^T + Q, F = I + f e_2^T with f = (-chord sin mid0, chord cos mid0, 0): closed form.
        f0, f1 = -chord * smid, chord * cmid
        p00, p01, p02, p11, p12, p22 = self._p6
        q0, q1, q2 = self._q_list
        a0, a1 = p02 + f0 * p22, p12 + f1 * p22  # (F P)[0:2, 2]
        b00 = p00 + f0 * p02
        b01 = p01 + f0 * p12
        b11 = p11 + f1 * p12
        n00 = b00 + f0 * a0 + q0
        n01 = b01 + f1 * (p02 + f0 * p22)
        n11 = b11 + f1 * a1 + q1
        n22 = p22 + q2
        self._p6 = (n00, n01, a0, n11, a1, n22)
        self._P_arr = None
        mx, my = (X[:2] @ self.weights).tolist()
        self._mean_cache = np.array([mx, my, (math.atan2(sm, cm) + 0.5 * dth + math.pi) % _TWO_PI - math.pi])
        self._noise_pending = False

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
        used = mask.tolist()  # K is small: Python any/all beat ndarray.any/all
        if not any(used):
            self._apply_pending_noise()
            return
        if all(used):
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
        logw -= np.maximum.reduce(logw)
        w = np.exp(logw)
        total = float(np.add.reduce(w))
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

    # Above this many particles the Gaussian-sum update runs over blocks of particles, so that its
    # ~25 elementwise passes stay in cache (at N = 50,000 the full-width work arrays are ~15 MB).
    _BLOCK = 8192

    def _work(self, kk: int, m: int) -> dict:
        """Work arrays for a Gaussian-sum update with kk bearings over blocks of m particles."""
        b = self._bufs.get((kk, m))
        if b is None:
            H = np.empty((3, kk, m))
            H[2] = -1.0  # the heading column of every H_ij, never overwritten
            b = self._bufs[(kk, m)] = {
                "D": np.empty((2, kk, m)), "T2": np.empty((2, kk, m)), "r2": np.empty((kk, m)), "H": H,
                "nu": np.empty((kk, m)), "t": np.empty((kk, m)), "G": np.empty((3, kk, m)),
                "Sd": np.empty((kk, m)), "c": np.empty((kk, m)), "s01": np.empty(m), "det": np.empty(m),
                "ll": np.empty(self.n),
            }
        return b

    def _kernel_update(self, z: FloatArray, lm: FloatArray) -> FloatArray:
        """Gaussian-sum update: EKF step of every kernel mean with the shared P.

        Per particle i and landmark j: H_ij = [a, b, -1] = [dy / r^2, -dx / r^2, -1], G_ij = P H_ij^T
        (one matmul for all i, j), S_i = [H_ij . G_il] + R, x_i += sum_j G_ij (S_i^-1 nu_i)_j.
        Returns log N(nu_i; 0, S_i) (N,) up to a constant. Work arrays are preallocated; large N
        runs in blocks of _BLOCK particles (every step is elementwise in i).
        """
        kk = lm.shape[0]
        mean_prior = self._mean()
        n = self.n
        m = n if n <= self._BLOCK else self._BLOCK
        b = self._work(kk, m)
        p00, p01, p02, p11, p12, p22 = self._p6
        # H is stored as [dy, dx] / r^2 (one divide, no negation); PD = P diag(1, -1, 1) maps it to P H^T.
        PD = np.array([[p00, -p01, p02], [p01, -p11, p12], [p02, -p12, p22]])
        lmT = self._lmT if lm is self.landmarks_xy else lm.T[:, :, None]
        zc = z[:, None]
        if m == n:
            ll = self._kernel_block(self._X, zc, lmT, PD, b, b["ll"])
            self._shared_update(mean_prior, lm)
            return ll
        ll = b["ll"]
        for i0 in range(0, n, m):
            i1 = min(n, i0 + m)
            if i1 - i0 == m:
                self._kernel_block(self._X[:, i0:i1], zc, lmT, PD, b, ll[i0:i1])
            else:  # the last, shorter block
                bl = self._work(kk, i1 - i0)
                self._kernel_block(self._X[:, i0:i1], zc, lmT, PD, bl, ll[i0:i1])
        self._shared_update(mean_prior, lm)
        return ll

    def _kernel_block(self, X: FloatArray, zc: FloatArray, lmT: FloatArray, PD: FloatArray, b: dict,
                      ll: FloatArray) -> FloatArray:
        """_kernel_update on one block of particles X (3, m) (a view, moved in place); writes ll (m,)."""
        kk, m = zc.shape[0], X.shape[1]
        D, T2, r2, H, nu, t, G = b["D"], b["T2"], b["r2"], b["H"], b["nu"], b["t"], b["G"]
        Sd, c, det = b["Sd"], b["c"], b["det"]
        np.subtract(lmT, X[:2, None, :], out=D)  # (dx, dy) = landmark - particle, (2, K, m)
        np.multiply(D, D, out=T2)
        np.add(T2[0], T2[1], out=r2)
        np.divide(D[::-1], r2, out=H[:2])  # (dy, dx) / r^2
        np.arctan2(D[1], D[0], out=nu)
        np.subtract(zc, nu, out=nu)
        nu += X[2]
        np.multiply(nu, 1.0 / _TWO_PI, out=t)  # wrap with one rint
        np.rint(t, out=t)
        t *= _TWO_PI
        nu -= t
        np.matmul(PD, H.reshape(3, kk * m), out=G.reshape(3, kk * m))  # G = P H^T
        np.multiply(H[0], G[0], out=Sd)  # S_jj = a G_0 + b G_1 - G_2 + R  (H[1] holds -b)
        np.multiply(H[1], G[1], out=t)
        Sd -= t
        Sd -= G[2]
        Sd += self.r_var
        if kk == 2:  # the common case: closed-form 2 x 2 inverse, both rows at once
            s01 = b["s01"]
            np.multiply(H[:2, 0], G[:2, 1], out=T2[:, 0])
            np.subtract(T2[0, 0], T2[1, 0], out=s01)
            s01 -= G[2, 1]
            np.multiply(Sd[0], Sd[1], out=det)
            np.multiply(s01, s01, out=ll)
            det -= ll
            np.multiply(Sd[::-1], nu, out=c)  # (s11 nu0, s00 nu1)
            np.multiply(nu[::-1], s01, out=t)  # (s01 nu1, s01 nu0)
            c -= t
            c /= det  # c = S^-1 nu
            logdet = np.log(det, out=det)
        elif kk == 1:
            np.divide(nu, Sd, out=c)
            logdet = np.log(Sd[0], out=det)
        else:
            S = np.einsum("ckn,cln->nkl", H * np.array([1.0, -1.0, 1.0])[:, None, None], G)
            S[:, np.arange(kk), np.arange(kk)] += self.r_var
            c[:] = np.linalg.solve(S, nu.T[:, :, None])[:, :, 0].T
            logdet = np.linalg.slogdet(S)[1]
        G *= c  # x_i += sum_j G_ij c_ij
        for j in range(kk):
            X += G[:, j]
        np.multiply(nu, c, out=t)  # log-likelihood -0.5 (nu^T S^-1 nu + log det S)
        if kk == 2:
            np.add(t[0], t[1], out=ll)
        else:
            np.sum(t, axis=0, out=ll)
        ll += logdet
        ll *= -0.5
        return ll

    def _shared_update(self, mean_prior: FloatArray, lm: FloatArray) -> None:
        """Shared kernel covariance: EKF update at the weighted mean, P <- P - P H^T S^-1 H P."""
        kk = lm.shape[0]
        mx, my = mean_prior[0], mean_prior[1]
        if kk == 2:  # closed form in scalars: g_j = P h_j, S = [h_j . g_l] + R, P -= g S^-1 g^T
            p00, p01, p02, p11, p12, p22 = self._p6
            (l0x, l0y), (l1x, l1y) = lm.tolist()
            dx, dy = l0x - mx, l0y - my
            r2 = dx * dx + dy * dy
            a0, b0 = dy / r2, -dx / r2
            dx, dy = l1x - mx, l1y - my
            r2 = dx * dx + dy * dy
            a1, b1 = dy / r2, -dx / r2
            g00, g01, g02 = p00 * a0 + p01 * b0 - p02, p01 * a0 + p11 * b0 - p12, p02 * a0 + p12 * b0 - p22
            g10, g11, g12 = p00 * a1 + p01 * b1 - p02, p01 * a1 + p11 * b1 - p12, p02 * a1 + p12 * b1 - p22
            r = self.r_var
            s00 = a0 * g00 + b0 * g01 - g02 + r
            s11 = a1 * g10 + b1 * g11 - g12 + r
            s01 = a0 * g10 + b0 * g11 - g12
            idet = 1.0 / (s00 * s11 - s01 * s01)
            i00, i11, i01 = s11 * idet, s00 * idet, -s01 * idet
            # K^T rows: k_c = S^-1 [g0c, g1c];  P -= sum_jl g_j S^-1_jl g_l^T
            u0, u1, u2 = i00 * g00 + i01 * g10, i00 * g01 + i01 * g11, i00 * g02 + i01 * g12
            v0, v1, v2 = i01 * g00 + i11 * g10, i01 * g01 + i11 * g11, i01 * g02 + i11 * g12
            n00 = p00 - (g00 * u0 + g10 * v0)
            n01 = p01 - (g00 * u1 + g10 * v1)
            n02 = p02 - (g00 * u2 + g10 * v2)
            n11 = p11 - (g01 * u1 + g11 * v1)
            n12 = p12 - (g01 * u2 + g11 * v2)
            n22 = p22 - (g02 * u2 + g12 * v2)
            self._p6 = (n00, n01, n02, n11, n12, n22)
            self._P_arr = None
            return
        d = lm - mean_prior[:2]
        r2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]
        Hm = np.empty((kk, 3))
        Hm[:, 0] = d[:, 1] / r2
        Hm[:, 1] = -d[:, 0] / r2
        Hm[:, 2] = -1.0
        P = self.P
        PHt = P @ Hm.T
        Sm = Hm @ PHt
        Sm.flat[:: kk + 1] += self.r_var
        Si = 1.0 / Sm if kk == 1 else np.linalg.inv(Sm)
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
