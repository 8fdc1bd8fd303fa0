"""The particle storage of the leader's particle filter: particles, weights, reweighting, resampling
and the read-out (weighted mean and covariance), shared by every proposal (pf_proposals.py,
pf_gaussian_sum.py).

Particles x_i = [p_x, p_y, theta] (m, m, rad), i = 0..N-1, with normalised weights w_i. They live in
one (7, N) structure-of-arrays store, so that every per-component operation runs on contiguous
memory and the weighted sums of the read-out are one matrix-vector product:

    row 0-2  the particles (3, N): p_x, p_y, theta (theta unwrapped between resamples)
    row 3-4  cos theta_i, sin theta_i (valid while the mean cache says so, see ``mean_cache``)
    row 5    the weights w_i
    row 6    ones (the weighted sum of this row is the normaliser sum w)

The store lives as long as the set (every write goes into it), so views of it made once stay valid;
a copy or a pickle carries the base arrays only and makes its own views (``__getstate__``).

Reweighting (``reweight``): log w_i <- log w_i + log p(z | i), w = exp(log w) / sum exp(log w); the
same product gives the mean, N_eff = (sum w)^2 / sum w^2 and the normaliser. If N_eff < ratio N:
systematic resampling (resampling.py), then optionally (``preserve_moments``) the resampled cloud
is mapped affinely back onto the weighted mean and covariance it was drawn from,
x <- mu + L_pre L_post^-1 (x - m), which undoes the resampling's loss of spread, and optionally
(``jitter_bandwidth`` h > 0) a regularised-PF kernel with Liu-West shrinkage,
x <- mu + a (x - mu) + h L eps, a = sqrt(1 - h^2), L L^T = cov.

The 3 x 3 Choleskys and the triangular L_pre L_post^-1 are Python scalar code (a LAPACK call costs
more than their 15 flops); the read-out works row by row on preallocated residual arrays.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from agents.estimation.resampling import systematic_resample
from protocol.angles import TWO_PI, wrap_f

FloatArray = NDArray[np.float64]

__all__ = ["ParticleSet", "wrap_residuals"]

INV_TWO_PI = 1.0 / TWO_PI
_add, _subtract, _multiply, _divide = np.add, np.subtract, np.multiply, np.divide
_rint, _exp, _cos, _sin, _matmul = np.rint, np.exp, np.cos, np.sin, np.matmul
_max_reduce = np.maximum.reduce


def wrap_residuals(a: FloatArray) -> FloatArray:
    """Wrap angle residuals to [-pi, pi] in place with one rint: a - 2 pi rint(a / 2 pi).

    Not the project's ``protocol.angles.wrap`` ([-pi, pi), a float modulo): a residual kernel that
    is cheaper per element, writes in place, and may return +pi (rint rounds halves to even), which
    is harmless wherever only the residual's size or a product with it is used."""
    a -= TWO_PI * np.rint(a * INV_TWO_PI)
    return a


def _cholesky3(a: FloatArray) -> tuple[float, ...] | None:
    """Lower Cholesky factor (l00, l10, l11, l20, l21, l22) of a symmetric 3 x 3 matrix, in Python
    floats; None unless positive definite, as np.linalg.cholesky would raise."""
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


class ParticleSet:
    """N weighted particles [p_x, p_y, theta] in one (7, N) store (module docstring).

    Args:
        n: number of particles N >= 1; the particles start at 0 (write ``X``), weights at 1 / N.
        rng: the filter's generator (resampling draws its offset and jitter from it).
        ess_ratio: resample when N_eff < ess_ratio N.
        preserve_moments: restore the weighted mean/covariance after each resample.
        jitter_bandwidth: regularisation bandwidth h in [0, 1) after each resample; 0 = off.

    Attributes the proposals read and write (all views of the store, made once):
        X (3, N) particles; w (N,) weights; logw (N,) log weights up to a constant;
        mean_cache: None, or (x, y, theta) of the weighted mean followed by sum w cos theta_i,
        sum w sin theta_i, or None, None (the sums only while rows 3-4 hold cos/sin of the current
        headings); whoever moves the particles or changes the weights sets it (and mean_vec) to None.
        mean_vec: None, or a new array whose [:3] is the cached mean (made by ``reweight``, handed
        out once by ``mean_array``).
    """

    _VIEWS = ("X", "w", "rows", "pred_views", "upd_views", "drows", "dT", "dwrows")

    def __init__(self, n: int, rng: np.random.Generator, *, ess_ratio: float, preserve_moments: bool,
                 jitter_bandwidth: float) -> None:
        self.n = n
        self.rng = rng
        self.ess_min = ess_ratio * n
        self.preserve_moments = preserve_moments
        self.jitter_bandwidth = jitter_bandwidth
        self.store: FloatArray = np.empty((7, n))
        self.store[6] = 1.0
        # per-step read-out work arrays: residuals d (3, N), weighted residuals, one (N,) scratch
        self._d = np.empty((3, n))
        self._dw = np.empty((3, n))
        self._tn = np.empty(n)
        self._make_views()
        self.X[...] = 0.0
        self.w.fill(1.0 / n)
        self.logw: FloatArray = np.zeros(n)
        self.mean_cache: tuple | None = None
        self.mean_vec: FloatArray | None = None
        self.n_eff: float = float(n)
        self.resample_count = 0

    def _make_views(self) -> None:
        st, d, dw = self.store, self._d, self._dw
        self.X: FloatArray = st[:3]
        self.w: FloatArray = st[5]
        self.rows = (st[0], st[1], st[2])
        # (xy, theta, cos/sin rows, cos, sin, d[:2], d[0], d[1]): the Gaussian-sum predict's operands
        self.pred_views = (st[:2], st[2], st[3:5], st[3], st[4], d[:2], d[0], d[1])
        self.upd_views = (st, st[5], st[2], st[3], st[4])
        self.drows = (d[0], d[1], d[2])
        self.dT = d.T
        self.dwrows = (dw[0], dw[1], dw[2])

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in self._VIEWS}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._make_views()

    def changed(self) -> None:
        """The particles or the weights were written from outside: drop the cached read-out."""
        self.mean_cache = None
        self.mean_vec = None

    # ---- weights ----------------------------------------------------------------------------------
    def reweight(self, loglik: FloatArray) -> None:
        """w_i *= exp(loglik_i), normalised; read-out (mean, N_eff) on the way; resample if N_eff is low.

        The log-likelihoods are at most -log det(S) / 2 <= -(K / 2) log R (S >= R I), so exp(logw)
        cannot overflow and needs no shift by max(logw) (a reduction) unless the weights come near
        underflow (an outlier for all particles; the bound keeps sum w^2 normal): then, and only
        then, they are shifted by the max.
        """
        logw = self.logw
        _add(logw, loglik, logw)
        store, w, th, cos_t, sin_t = self.upd_views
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
        mth = wrap_f(math.atan2(s_sum, c_sum))
        self.mean_cache = (mx, my, mth, c_sum, s_sum)
        r[0], r[1], r[2] = mx, my, mth
        self.mean_vec = r
        self.n_eff = n_eff = total * total / sww
        if n_eff < self.ess_min:
            self.resample()

    def resample(self) -> None:
        """Systematic resampling, then (optionally) moment restoration and kernel jitter."""
        restore = self.preserve_moments or self.jitter_bandwidth > 0.0
        if restore:
            mean_pre, cov_pre = self.moments()
        idx = systematic_resample(self.w, self.rng)
        X = self.X
        X[...] = X[:, idx]  # in place: the store (and the views of it) stays
        self.w.fill(1.0 / self.n)
        self.logw.fill(0.0)
        self.resample_count += 1
        self.mean_cache = None
        self.mean_vec = None
        wrap_residuals(X[2])
        if not restore:
            return
        L_pre = _cholesky3(cov_pre)
        if L_pre is None:
            return
        Xn = X
        if self.preserve_moments:
            # Undo the resampling's loss of spread ("genetic drift"): map the resampled cloud's sample
            # mean/cov onto the weighted mean/cov it was drawn from: x <- mu + L_pre L_post^-1 (x - m).
            mean_post, cov_post = self.moments()  # leaves d = x - m (theta wrapped) in self._d
            L_post = _cholesky3(cov_post)
            if L_post is not None:
                Xn = mean_pre[:, None] + _lower3(_times_inverse3(L_pre, L_post)) @ self._d
        h = self.jitter_bandwidth
        if h > 0.0:
            d = Xn - mean_pre[:, None]
            wrap_residuals(d[2])
            eps = self.rng.standard_normal((3, self.n))
            Xn = mean_pre[:, None] + math.sqrt(1.0 - h * h) * d + h * (_lower3(L_pre) @ eps)
        if Xn is not X:
            X[...] = Xn
            wrap_residuals(X[2])
        self.mean_cache = None
        self.mean_vec = None

    # ---- read-out ---------------------------------------------------------------------------------
    def mean_array(self) -> FloatArray:
        """Weighted mean [x, y, circular mean of theta] as a new (3,) array; caches the floats."""
        r = self.mean_vec
        if r is not None:  # made by reweight, handed out once
            self.mean_vec = None
            return r[:3]
        mc = self.mean_cache
        if mc is not None:
            return np.array(mc[:3])
        store = self.store
        th = self.X[2]
        np.cos(th, out=store[3])
        np.sin(th, out=store[4])
        r = store[:5] @ self.w  # weighted sums of x, y, (theta), cos, sin
        mx, my, _, c_sum, s_sum = r.tolist()
        mth = wrap_f(math.atan2(s_sum, c_sum))
        self.mean_cache = (mx, my, mth, c_sum, s_sum)
        mean = r[:3]
        mean[2] = mth
        return mean

    def mean3(self) -> tuple:
        """Weighted mean (x, y, circular mean of theta, ...) as floats, cached until the cloud changes."""
        if self.mean_cache is None:
            self.mean_array()
        return self.mean_cache

    def moments(self) -> tuple[FloatArray, FloatArray]:
        """(weighted mean (3,), weighted covariance (3, 3) of the residuals, theta's wrapped)."""
        mean = self.mean_array()
        mc = self.mean_cache
        (x, y, th), (d0, d1, d2), (e0, e1, e2), t, w = self.rows, self.drows, self.dwrows, self._tn, self.w
        # row by row with scalars: plain contiguous loops (no broadcasting)
        _subtract(x, mc[0], d0)
        _subtract(y, mc[1], d1)
        _subtract(th, mc[2], d2)
        _multiply(d2, INV_TWO_PI, t)  # wrap_residuals(d2), as ufunc calls on the scratch row
        _rint(t, t)
        _multiply(t, TWO_PI, t)
        _subtract(d2, t, d2)
        _multiply(d0, w, e0)
        _multiply(d1, w, e1)
        _multiply(d2, w, e2)
        return mean, _matmul(self._dw, self.dT)
