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

How the per-step cost is kept low (LeaderCore.step runs this at 100 Hz on a shared 2-core machine,
where every step starts with cold caches, so the number of distinct numpy calls is what counts):

* One (7, N) store holds the particles (rows 0-2), cos/sin of their headings (3-4), the weights (5)
  and ones (6). At the end of each update, one matrix-vector product with the unnormalised weights
  gives sum w x, sum w y, sum w cos, sum w sin, sum w^2 and sum w: the mean, N_eff and the
  normaliser at once, cached as floats. The weights need no shift by max(log w) (the
  log-likelihoods are bounded above by -(K/2) log R); that reduction runs only if they come near
  underflow.
* ``predict`` (Gaussian sum) reuses those cos/sin rows and sums: cos/sin of the arc's mid-heading
  are the stored ones turned by dth / 2 (angle addition: two multiplies instead of sin and cos
  passes; straight steps use them as they are), and the new mean is the old one plus chord times
  the turned sums.
* The K = 2 Gaussian-sum update (``_kernel2``) runs the arithmetic of ``_kernel_block`` in the same
  order, but every ufunc call sees same-shape contiguous rows or scalars (numpy's plain loop; the
  broadcasting iterator costs several times more per call at N = 500), on work arrays and views
  made once; the (3, 3) P diag(1, -1, 1) is filled by nine scalar stores.
* The read-out works row by row on preallocated residual arrays; the 3 x 3 Choleskys and the
  triangular L_pre L_post^-1 of the resampling are Python scalar code.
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


_INV_TWO_PI = 1.0 / _TWO_PI
_add, _subtract, _multiply, _divide = np.add, np.subtract, np.multiply, np.divide
_rint, _log, _arctan2, _matmul = np.rint, np.log, np.arctan2, np.matmul
_exp, _cos, _sin = np.exp, np.cos, np.sin
_max_reduce, _add_reduce = np.maximum.reduce, np.add.reduce


def _cholesky3(a: FloatArray) -> tuple[float, ...] | None:
    """Lower Cholesky factor (l00, l10, l11, l20, l21, l22) of a symmetric 3 x 3 matrix, in Python
    floats (a LAPACK call costs more than these 15 flops); None unless positive definite, as
    np.linalg.cholesky would raise."""
    (a00, _, _), (a10, a11, _), (a20, a21, a22) = a.tolist()
    if not a00 > 0.0:
        return None
    l00 = math.sqrt(a00)
    l10, l20 = a10 / l00, a20 / l00
    p = a11 - l10 * l10
    if not p > 0.0:
        return None
    l11 = math.sqrt(p)
    l21 = (a21 - l20 * l10) / l11
    p = a22 - l20 * l20 - l21 * l21
    if not p > 0.0:
        return None
    return l00, l10, l11, l20, l21, math.sqrt(p)


def _times_inverse3(A: tuple[float, ...], B: tuple[float, ...]) -> tuple[float, ...]:
    """A B^-1 for lower-triangular 3 x 3 A, B given as (l00, l10, l11, l20, l21, l22)."""
    a00, a10, a11, a20, a21, a22 = A
    b00, b10, b11, b20, b21, b22 = B
    i00, i11, i22 = 1.0 / b00, 1.0 / b11, 1.0 / b22  # B^-1, lower triangular
    i10 = -b10 * i00 * i11
    i21 = -b21 * i11 * i22
    i20 = -(b20 * i00 + b21 * i10) * i22
    return (a00 * i00, a10 * i00 + a11 * i10, a11 * i11,
            a20 * i00 + a21 * i10 + a22 * i20, a21 * i11 + a22 * i21, a22 * i22)


def _lower3(L: tuple[float, ...]) -> FloatArray:
    l00, l10, l11, l20, l21, l22 = L
    return np.array(((l00, 0.0, 0.0), (l10, l11, 0.0), (l20, l21, l22)))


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
        n = self.n
        self.k = self.landmarks_xy.shape[0]
        self.rng = rng
        self.proposal: Proposal = proposal
        self._gs = proposal == "gaussian_sum"
        self.jitter_bandwidth = float(jitter_bandwidth)
        self.preserve_moments = bool(preserve_moments)
        self.q_std = np.asarray(params.process_std, dtype=np.float64)
        self.q_var = self.q_std**2
        self._Q = np.diag(self.q_var)
        self._q_list = self.q_var.tolist()
        self.r_std = float(params.bearing_std_rad)
        self.r_var = self.r_std**2
        self.ess_ratio = float(params.resample_ess_ratio)
        self._ess_min = self.ess_ratio * n
        mean0 = np.asarray(params.init_mean, dtype=np.float64)
        std0 = np.asarray(params.init_std, dtype=np.float64)
        split = prior_split if proposal == "gaussian_sum" else 1.0
        self._P_arr: FloatArray | None = None
        self.P = np.diag((1.0 - split) * std0**2)  # shared kernel covariance (0 unless GS)
        x0 = mean0 + math.sqrt(split) * std0 * rng.standard_normal((n, 3))
        x0[:, 2] = wrap(x0[:, 2])
        # One (7, N) store: rows 0-2 the particles (3, N), rows 3-4 cos and sin of their headings,
        # row 5 the weights, row 6 ones, so that after an update the weighted sums of x, y, cos, sin,
        # w (for N_eff) and 1 (the normaliser) are one matrix-vector product. The particles live in
        # this buffer for the filter's lifetime (every write goes into it), so views of it stay valid.
        self._store: FloatArray = np.empty((7, n))
        self._store[6] = 1.0
        # per-step read-out work arrays: residuals d (3, N), weighted residuals, one (N,) scratch
        self._d = np.empty((3, n))
        self._dw = np.empty((3, n))
        self._tn = np.empty(n)
        self._make_views()
        self._X[...] = x0.T
        self._w.fill(1.0 / n)
        self._logw: FloatArray = np.zeros(n)  # log weights up to a constant
        self._noise_pending = False
        # (x, y, theta) of the weighted mean, then sum w cos theta_i, sum w sin theta_i, or None, None
        # (the sums are there only while rows 3-4 hold cos/sin of the current headings); the whole
        # cache is None once the particles or the weights change.
        self._mean_cache: tuple | None = None
        self._mean_vec: FloatArray | None = None  # a new array whose [:3] is the cached mean
        self.n_eff: float = float(n)
        self.resample_count = 0
        self._bufs: dict = {}  # work arrays of the general update (see _work)
        self._lmT = np.ascontiguousarray(self.landmarks_xy.T)[:, :, None]  # (2, K, 1)
        self._lm_list = self.landmarks_xy.tolist()
        self._PD = np.empty((3, 3))  # P diag(1, -1, 1) for the update
        self._Pbuf = np.empty((3, 3))  # P for estimate()

    # Views of the store and work arrays, made once (slicing costs more than using a view). A copy
    # or pickle carries the base arrays only and makes its own views (see __getstate__).
    _VIEWS = ("_X", "_w", "_rows", "_pred_views", "_upd_views", "_drows", "_dT", "_dwrows")

    def _make_views(self) -> None:
        st, d, dw = self._store, self._d, self._dw
        self._X: FloatArray = st[:3]  # the particles (3, N)
        self._w: FloatArray = st[5]  # the weights (the public `weights` is a copy)
        self._rows = (st[0], st[1], st[2])
        self._pred_views = (st[:2], st[2], st[3:5], st[3], st[4], d[:2], d[0], d[1])
        self._upd_views = (st, st[5], st[2], st[3], st[4])
        self._drows = (d[0], d[1], d[2])
        self._dT = d.T
        self._dwrows = (dw[0], dw[1], dw[2])
        self._plan2_cache = None  # work arrays and views of the K = 2 update (_plan2)

    def __getstate__(self) -> dict:
        state = {k: v for k, v in self.__dict__.items() if k not in self._VIEWS}
        state["_plan2_cache"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._make_views()

    # ---- shared kernel covariance: six floats, a (3, 3) array on demand ----------------------------
    @property
    def P(self) -> FloatArray:
        """(3, 3) shared kernel covariance ("gaussian_sum"; zeros otherwise)."""
        if self._P_arr is None:
            p00, p01, p02, p11, p12, p22 = self._p6
            self._P_arr = np.array((p00, p01, p02, p01, p11, p12, p02, p12, p22)).reshape(3, 3)
        return self._P_arr

    @P.setter
    def P(self, value: FloatArray) -> None:
        a = np.array(value, dtype=np.float64).reshape(3, 3)
        self._p6 = (float(a[0, 0]), float(a[0, 1]), float(a[0, 2]), float(a[1, 1]), float(a[1, 2]), float(a[2, 2]))
        self._P_arr = a

    # ---- particles as (N, 3), weights --------------------------------------------------------------
    @property
    def particles(self) -> FloatArray:
        """(N, 3) view of the particle states [p_x, p_y, theta] (theta possibly unwrapped)."""
        return self._X.T

    @particles.setter
    def particles(self, value: FloatArray) -> None:
        self._X[...] = check_shape("particles", value, (self.n, 3)).T
        self._mean_cache = None
        self._mean_vec = None

    @property
    def weights(self) -> FloatArray:
        """(N,) normalised particle weights (a copy; assign to set them)."""
        return self._w.copy()

    @weights.setter
    def weights(self, value: FloatArray) -> None:
        self._w[...] = check_shape("weights", value, (self.n,))
        self._mean_cache = None
        self._mean_vec = None

    # ---- steps ------------------------------------------------------------------------------------
    def predict(self, v: float, w: float, dt_s: float) -> None:
        """Propagate every particle through f over dt with input (v m/s, w rad/s)."""
        if not (math.isfinite(v) and math.isfinite(w) and dt_s > 0):
            raise ValueError(f"predict needs finite v, w and dt_s > 0, got v={v}, w={w}, dt_s={dt_s}")
        if self._noise_pending:
            self._apply_pending_noise()
        dth = w * dt_s
        chord = v * dt_s if abs(dth) < 1e-9 else 2.0 * v / w * math.sin(dth / 2.0)
        X = self._X
        if not self._gs:
            x, y, th = X
            mid = th + dth / 2.0
            x += chord * np.cos(mid)
            y += chord * np.sin(mid)
            th += dth
            self._mean_cache = None
            self._mean_vec = None
            self._noise_pending = True
            return
        xy, th, cs, cos_t, sin_t, tmp, tmp0, tmp1 = self._pred_views
        mc = self._mean_cache
        if mc is not None and mc[3] is not None:
            # Rows 3-4 hold cos/sin of the headings and mc their weighted sums (from the update):
            # turn them by a = dth / 2 (cos(t + a) = cos t cos a - sin t sin a, ...) instead of new
            # sin/cos passes: chord (cos, sin)(mid) = A (cos t, sin t) + B (-sin t, cos t).
            half = 0.5 * dth
            ca, sa = math.cos(half), math.sin(half)
            c_sum, s_sum = mc[3], mc[4]
            cm, sm = ca * c_sum - sa * s_sum, sa * c_sum + ca * s_sum
            if sa == 0.0:  # straight: mid = theta, the step is chord (cos, sin)(theta)
                _multiply(cs, chord, cs)
                _add(xy, cs, xy)
            else:
                A, B = chord * ca, chord * sa
                _multiply(sin_t, -B, tmp0)
                _multiply(cos_t, B, tmp1)
                _multiply(cs, A, cs)
                _add(xy, cs, xy)
                _add(xy, tmp, xy)
        else:
            np.add(th, 0.5 * dth, out=sin_t)  # mid
            np.cos(sin_t, out=cos_t)
            np.sin(sin_t, out=sin_t)
            # sum w cos(mid), sum w sin(mid): the circular mean of the headings turned by dth/2, i.e.
            # the arc's mid-heading at the weighted mean (F's linearisation point).
            cm, sm = (cs @ self._w).tolist()
            cs *= chord
            xy += cs
        nrm = math.hypot(cm, sm)
        if nrm > 0.0:
            cmid, smid = cm / nrm, sm / nrm
        else:
            cmid, smid = 1.0, 0.0
        _add(th, dth, th)
        # P <- F P F^T + Q, F = I + f e_2^T with f = (-chord sin mid0, chord cos mid0, 0): closed form.
        f0, f1 = -chord * smid, chord * cmid
        p00, p01, p02, p11, p12, p22 = self._p6
        q0, q1, q2 = self._q_list
        a0, a1 = p02 + f0 * p22, p12 + f1 * p22  # (F P)[0:2, 2]
        self._p6 = (p00 + f0 * p02 + f0 * a0 + q0, p01 + f0 * p12 + f1 * a0, a0,
                    p11 + f1 * p12 + f1 * a1 + q1, a1, p22 + q2)
        self._P_arr = None
        # The weighted mean moves by chord * (sum w cos mid, sum w sin mid) from the last one.
        if mc is None:
            mx, my = (xy @ self._w).tolist()
        else:
            mx, my = mc[0] + chord * cm, mc[1] + chord * sm
        self._mean_cache = (mx, my, (math.atan2(sm, cm) + 0.5 * dth + math.pi) % _TWO_PI - math.pi, None, None)
        self._mean_vec = None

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
            self._apply_pending_noise()
            return
        if all(used):
            lm, zvl, lml = self.landmarks_xy, zl, self._lm_list
        else:
            lm = self.landmarks_xy[np.array(used)]
            zvl = [b for b, ok in zip(zl, used) if ok]
            lml = lm.tolist()
        if self._gs:
            if len(lml) == 2 and self.n <= self._BLOCK:
                loglik = self._kernel2(zvl, lm, lml)
            else:
                loglik = self._kernel_update(zvl, lm, lml)
        elif self.proposal == "linearized" and self._noise_pending:
            zv = np.array(zvl)
            loglik = self._linearized_move(zv, lm)
        else:
            zv = np.array(zvl)
            self._apply_pending_noise()
            x, y, th = self._X
            loglik = np.zeros(self.n)
            for j in range(lm.shape[0]):
                nu = _wrap_fast(zv[j] - np.arctan2(lm[j, 1] - y, lm[j, 0] - x) + th)
                nu *= nu
                loglik -= nu
            loglik *= 0.5 / self.r_var
        # Weights: w_i = exp(logw_i) / sum_j exp(logw_j) with logw = log(previous w) + loglik. The
        # log-likelihoods are at most -log det(S) / 2 <= -(K / 2) log R (S >= R I), so exp(logw)
        # cannot overflow and needs no shift by max(logw) (a reduction) unless the weights come
        # near underflow (an outlier for all particles; the bound keeps sum w^2 normal): then, and
        # only then, shift by the max.
        logw = self._logw
        _add(logw, loglik, logw)
        store, w, th, cos_t, sin_t = self._upd_views
        _exp(logw, w)
        # the read-out: sums of x, y, (theta), cos, sin, w and 1 weighted by the unnormalised w in
        # one product (the last is the normaliser), then the weights are normalised
        _cos(th, cos_t)
        _sin(th, sin_t)
        r = _matmul(store, w)
        sx, sy, _, sc, ss, sww, total = r.tolist()
        if not 1e-100 < total < math.inf:
            _subtract(logw, _max_reduce(logw), logw)
            _exp(logw, w)
            r = _matmul(store, w)
            sx, sy, _, sc, ss, sww, total = r.tolist()
        _divide(w, total, w)
        _subtract(logw, math.log(total), logw)  # logw = log(w): its max <= 0
        mx, my, c_sum, s_sum = sx / total, sy / total, sc / total, ss / total
        mth = (math.atan2(s_sum, c_sum) + math.pi) % _TWO_PI - math.pi
        self._mean_cache = (mx, my, mth, c_sum, s_sum)
        r[0], r[1], r[2] = mx, my, mth
        self._mean_vec = r
        self.n_eff = n_eff = total * total / sww
        if n_eff < self._ess_min:
            self._resample()

    def _apply_pending_noise(self) -> None:
        if self._noise_pending:
            self._X += self.q_std[:, None] * self.rng.standard_normal((3, self.n))
            self._noise_pending = False
            self._mean_cache = None
            self._mean_vec = None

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

    def _plan2(self) -> tuple:
        """Work arrays for the K = 2 Gaussian-sum update over all N particles at once, and every view
        of them (and of the particle store, which never moves) that the update uses, made once.
        Every array the update's ufuncs see is contiguous and of the same shape as the others (or a
        scalar): numpy then runs its plain loop, not the general broadcasting iterator, which costs
        several times more per call at this size."""
        pl = self._plan2_cache
        if pl is None:
            n = self.n
            X = self._X
            D, T2, r2 = np.empty((2, 2, n)), np.empty((2, 2, n)), np.empty((2, n))  # D = [dx; dy] (2, K, N)
            H = np.empty((3, 2, n))
            H[2] = -1.0  # the heading column of every H_ij, never overwritten
            G = np.empty((3, 2, n))
            nu, t, Sd, c = np.empty((2, n)), np.empty((2, n)), np.empty((2, n)), np.empty((2, n))
            s01, det, ll = np.empty(n), np.empty(n), np.empty(n)
            (l0x, l0y), (l1x, l1y) = self.landmarks_xy.tolist() if self.k == 2 else ((0.0, 0.0), (0.0, 0.0))
            c0d = [np.array(v) for v in (l0x, l0y, l1x, l1y, _TWO_PI, _INV_TWO_PI, self.r_var, -0.5)]
            pl = self._plan2_cache = (
                X[0], X[1], X[2], D, D[0], D[1], D[0, 0], D[0, 1], D[1, 0], D[1, 1], T2, T2[0], T2[1], r2,
                H[0], H[1], H[0, 0], H[1, 0], H.reshape(3, 2 * n),
                G.reshape(3, 2 * n), G[0], G[1], G[2], G[0, 0], G[0, 1], G[1, 0], G[1, 1], G[2, 0], G[2, 1],
                nu, nu[0], nu[1], t, t[0], t[1], Sd, Sd[0], Sd[1], s01, det, c, c[0], c[1], ll,
                self._PD, *c0d,
            )
        return pl

    def _kernel_update(self, zl: list, lm: FloatArray, lml: list) -> FloatArray:
        """Gaussian-sum update (the general case; K = 2 in one block goes to _kernel2): EKF step of
        every kernel mean with the shared P.

        Per particle i and landmark j: H_ij = [a, b, -1] = [dy / r^2, -dx / r^2, -1], G_ij = P H_ij^T
        (one matmul for all i, j), S_i = [H_ij . G_il] + R, x_i += sum_j G_ij (S_i^-1 nu_i)_j.
        Returns log N(nu_i; 0, S_i) (N,) up to a constant. Work arrays are preallocated; large N
        runs in blocks of _BLOCK particles (every step is elementwise in i).
        """
        kk = len(lml)
        mc = self._mean_cache if self._mean_cache is not None else self._mean3()
        mx, my = mc[0], mc[1]
        n = self.n
        m = n if n <= self._BLOCK else self._BLOCK
        p00, p01, p02, p11, p12, p22 = self._p6
        # H is stored as [dy, dx] / r^2 (one divide, no negation); PD = P diag(1, -1, 1) maps it to P H^T.
        PD = np.array(((p00, -p01, p02), (p01, -p11, p12), (p02, -p12, p22)))
        zc = np.array(zl)[:, None]
        lmT = self._lmT if lm is self.landmarks_xy else lm.T[:, :, None]
        b = self._work(kk, m)
        ll = b["ll"]
        if m == n:
            self._kernel_block(self._X, zc, lmT, PD, b, ll)
        else:
            for i0 in range(0, n, m):
                i1 = min(n, i0 + m)
                bl = b if i1 - i0 == m else self._work(kk, i1 - i0)  # the last block may be shorter
                self._kernel_block(self._X[:, i0:i1], zc, lmT, PD, bl, ll[i0:i1])
        self._shared_update(mx, my, lm, lml)
        return ll

    def _kernel2(self, zl: list, lm: FloatArray, lml: list) -> FloatArray:
        """_kernel_update for K = 2 and one block: the same arithmetic in the same order as
        _kernel_block, written as per-row ufunc calls on the contiguous views of _plan2 (no
        broadcasting, no strides), constants as 0-d arrays (cheaper operands than Python floats)."""
        (x, y, th, D, DX, DY, dx0, dx1, dy0, dy1, T2, T2x, T2y, r2, H0, H1, H00, H10, Hf,
         Gf, G0, G1, G2, G00, G01, G10, G11, G20, G21,
         nu, nu0, nu1, t, t0, t1, Sd, Sd0, Sd1, s01, det, c, c0, c1, ll,
         PD, l0x, l0y, l1x, l1y, two_pi, inv_two_pi, r_var, m_half) = self._plan2()
        if lml is not self._lm_list:
            (l0x, l0y), (l1x, l1y) = lml
        z0, z1 = zl
        mc = self._mean_cache if self._mean_cache is not None else self._mean3()
        p00, p01, p02, p11, p12, p22 = self._p6
        # PD = P diag(1, -1, 1) maps H, stored as [dy, dx] / r^2 (no negation), to P H^T. Nine scalar
        # stores: cheaper than any sequence-to-array path, cold or hot.
        PD[0, 0], PD[0, 1], PD[0, 2] = p00, -p01, p02
        PD[1, 0], PD[1, 1], PD[1, 2] = p01, -p11, p12
        PD[2, 0], PD[2, 1], PD[2, 2] = p02, -p12, p22
        # ufuncs with a positional out (kwargs cost more per call); in-place a -= b as sub(a, b, a)
        _subtract(l0x, x, dx0)  # (dx, dy) = landmark - particle
        _subtract(l1x, x, dx1)
        _subtract(l0y, y, dy0)
        _subtract(l1y, y, dy1)
        _multiply(D, D, T2)
        _add(T2x, T2y, r2)
        _divide(DY, r2, H0)  # H is stored as (dy, dx) / r^2
        _divide(DX, r2, H1)
        _arctan2(DY, DX, nu)
        _subtract(z0, nu0, nu0)
        _subtract(z1, nu1, nu1)
        _add(nu0, th, nu0)
        _add(nu1, th, nu1)
        _multiply(nu, inv_two_pi, t)  # wrap with one rint
        _rint(t, t)
        _multiply(t, two_pi, t)
        _subtract(nu, t, nu)
        _matmul(PD, Hf, Gf)  # G = P H^T
        _multiply(H0, G0, Sd)  # S_jj = a G_0 + b G_1 - G_2 + R  (H[1] holds -b)
        _multiply(H1, G1, t)
        _subtract(Sd, t, Sd)
        _subtract(Sd, G2, Sd)
        _add(Sd, r_var, Sd)
        _multiply(H00, G01, s01)  # S_01
        _multiply(H10, G11, t0)
        _subtract(s01, t0, s01)
        _subtract(s01, G21, s01)
        _multiply(Sd0, Sd1, det)
        _multiply(s01, s01, t0)
        _subtract(det, t0, det)
        _multiply(Sd1, nu0, c0)  # c = S^-1 nu = (s11 nu0 - s01 nu1, s00 nu1 - s01 nu0) / det
        _multiply(s01, nu1, t0)
        _subtract(c0, t0, c0)
        _multiply(Sd0, nu1, c1)
        _multiply(s01, nu0, t1)
        _subtract(c1, t1, c1)
        _divide(c0, det, c0)
        _divide(c1, det, c1)
        _log(det, det)
        _multiply(G0, c, G0)  # x_i += sum_j G_ij c_ij
        _multiply(G1, c, G1)
        _multiply(G2, c, G2)
        _add(x, G00, x)
        _add(x, G01, x)
        _add(y, G10, y)
        _add(y, G11, y)
        _add(th, G20, th)
        _add(th, G21, th)
        _multiply(nu, c, t)  # log-likelihood -0.5 (nu^T S^-1 nu + log det S)
        _add(t0, t1, ll)
        _add(ll, det, ll)
        _multiply(ll, m_half, ll)
        self._shared_update(mc[0], mc[1], lm, lml)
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
        np.multiply(nu, _INV_TWO_PI, out=t)  # wrap with one rint
        np.rint(t, out=t)
        t *= _TWO_PI
        nu -= t
        np.matmul(PD, H.reshape(3, kk * m), out=G.reshape(3, kk * m))  # G = P H^T
        np.multiply(H[0], G[0], out=Sd)  # S_jj = a G_0 + b G_1 - G_2 + R  (H[1] holds -b)
        np.multiply(H[1], G[1], out=t)
        Sd -= t
        Sd -= G[2]
        Sd += self.r_var
        if kk == 2:  # closed-form 2 x 2 inverse, both rows at once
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

    def _shared_update(self, mx: float, my: float, lm: FloatArray, lml: list) -> None:
        """Shared kernel covariance: EKF update at the weighted mean, P <- P - P H^T S^-1 H P."""
        kk = len(lml)
        if kk == 2:  # closed form in scalars: g_j = P h_j, S = [h_j . g_l] + R, P -= g S^-1 g^T
            p00, p01, p02, p11, p12, p22 = self._p6
            (l0x, l0y), (l1x, l1y) = lml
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
            self._p6 = (p00 - (g00 * u0 + g10 * v0), p01 - (g00 * u1 + g10 * v1), p02 - (g00 * u2 + g10 * v2),
                        p11 - (g01 * u1 + g11 * v1), p12 - (g01 * u2 + g11 * v2), p22 - (g02 * u2 + g12 * v2))
            self._P_arr = None
            return
        d = lm - np.array([mx, my])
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
        idx = systematic_resample(self._w, self.rng)
        X = self._X
        X[...] = X[:, idx]  # in place: the particle store (and the views of it) stays
        self._w.fill(1.0 / self.n)
        self._logw.fill(0.0)
        self.resample_count += 1
        self._mean_cache = None
        self._mean_vec = None
        _wrap_fast(X[2])
        if not restore:
            return
        L_pre = _cholesky3(cov_pre)
        if L_pre is None:
            return
        Xn = X
        if self.preserve_moments:
            # Undo the resampling's loss of spread ("genetic drift"): map the resampled cloud's sample
            # mean/cov onto the weighted mean/cov it was drawn from: x <- mu + L_pre L_post^-1 (x - m).
            mean_post, cov_post = self._moments()  # leaves d = x - m (theta wrapped) in self._d
            L_post = _cholesky3(cov_post)
            if L_post is not None:
                Xn = mean_pre[:, None] + _lower3(_times_inverse3(L_pre, L_post)) @ self._d
        h = self.jitter_bandwidth
        if h > 0.0:
            d = Xn - mean_pre[:, None]
            _wrap_fast(d[2])
            eps = self.rng.standard_normal((3, self.n))
            Xn = mean_pre[:, None] + math.sqrt(1.0 - h * h) * d + h * (_lower3(L_pre) @ eps)
        if Xn is not X:
            X[...] = Xn
            _wrap_fast(X[2])
        self._mean_cache = None
        self._mean_vec = None

    # ---- read-out ---------------------------------------------------------------------------------
    def _mean_array(self) -> FloatArray:
        """Weighted mean [x, y, circular mean of theta] as a new (3,) array; caches the floats."""
        r = self._mean_vec
        if r is not None:  # made by the update, handed out once
            self._mean_vec = None
            return r[:3]
        mc = self._mean_cache
        if mc is not None:
            return np.array(mc[:3])
        store = self._store
        th = self._X[2]
        np.cos(th, out=store[3])
        np.sin(th, out=store[4])
        r = store[:5] @ self._w  # weighted sums of x, y, (theta), cos, sin
        mx, my, _, c_sum, s_sum = r.tolist()
        mth = (math.atan2(s_sum, c_sum) + math.pi) % _TWO_PI - math.pi
        self._mean_cache = (mx, my, mth, c_sum, s_sum)
        mean = r[:3]
        mean[2] = mth
        return mean

    def _mean3(self) -> tuple:
        """Weighted mean (x, y, circular mean of theta, ...) as floats, cached until the cloud changes."""
        if self._mean_cache is None:
            self._mean_array()
        return self._mean_cache

    def _moments(self) -> tuple[FloatArray, FloatArray]:
        """(weighted mean (3,), weighted covariance (3, 3) of the residuals, theta's wrapped)."""
        mean = self._mean_array()
        mc = self._mean_cache
        (x, y, th), (d0, d1, d2), (e0, e1, e2), t, w = self._rows, self._drows, self._dwrows, self._tn, self._w
        # row by row with scalars: plain contiguous loops (no broadcasting)
        _subtract(x, mc[0], d0)
        _subtract(y, mc[1], d1)
        _subtract(th, mc[2], d2)
        _multiply(d2, _INV_TWO_PI, t)  # wrap theta's residuals with one rint
        _rint(t, t)
        _multiply(t, _TWO_PI, t)
        _subtract(d2, t, d2)
        _multiply(d0, w, e0)
        _multiply(d1, w, e1)
        _multiply(d2, w, e2)
        return mean, _matmul(self._dw, self._dT)

    def estimate(self) -> tuple[FloatArray, FloatArray]:
        """(mean (3,), cov (3, 3)): weighted mean with circular mean of theta; wrapped residuals;
        for "gaussian_sum" the kernel covariance P is added to the spread of the kernel means."""
        if self._noise_pending:
            self._apply_pending_noise()
        mean, cov = self._moments()
        p00, p01, p02, p11, p12, p22 = self._p6
        P = self._Pbuf
        P[0, 0], P[0, 1], P[0, 2] = p00, p01, p02
        P[1, 0], P[1, 1], P[1, 2] = p01, p11, p12
        P[2, 0], P[2, 1], P[2, 2] = p02, p12, p22
        _add(cov, P, cov)
        return mean, cov
