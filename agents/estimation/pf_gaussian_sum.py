"""The Gaussian-sum proposal of the leader's particle filter (the default).

Gaussian-sum particle filter (Kotecha & Djuric 2003) with a shared kernel covariance: particle i is
the mean of a kernel N(x_i, P). The prior N(m0, P0) is split into particle spread s P0 and kernel
(1 - s) P0 (s = ``prior_split``).

    predict: x_i <- f(x_i), P <- F P F^T + Q (F at the weighted mean);
    update:  each kernel takes the EKF step with its own H_i, S_i = H_i P H_i^T + R,
             x_i <- x_i + P H_i^T S_i^-1 nu_i, w_i *= N(nu_i; 0, S_i);
             P <- P - P H^T S^-1 H P at the weighted mean.

Mean = sum w_i x_i (circular for theta); covariance = P + sum w_i (x_i - mean)(x_i - mean)^T.
Why: with process noise this small (0.005 per step) against a posterior spread of ~0.15 m, a
sampling PF needs ~(0.15 / 0.005)^2 = 900 steps to re-diversify, and its weighted cloud random-walks
in the weakly observed (range) direction (docs/leader.md). The kernels carry that near-Gaussian part
exactly; the particles keep the non-Gaussian part (the spread of kernel means, resampled).

How the per-step cost is kept low (LeaderCore.step runs this at 100 Hz on a shared 2-core machine,
where every step starts with cold caches, so the number of distinct numpy calls is what counts):

* ``predict`` reuses the cos/sin rows of the particle store and their weighted sums from the last
  update: cos/sin of the arc's mid-heading are the stored ones turned by dth / 2 (angle addition:
  two multiplies instead of sin and cos passes; straight steps use them as they are), and the new
  mean is the old one plus chord times the turned sums. P is six Python floats.
* The K = 2 update (``_kernel2_for``) runs the arithmetic of ``_kernel_block`` in the same order,
  but every ufunc call sees same-shape contiguous rows or scalars (numpy's plain loop; the broadcasting
  iterator costs several times more per call at N = 500), on work arrays and views made once; the
  (3, 3) P diag(1, -1, 1) is filled by nine scalar stores.
* Large N runs the general update in blocks of ``block`` particles (every step is elementwise in i).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from agents.estimation.pf_particles import INV_TWO_PI, ParticleSet
from agents.estimation.pf_proposals import Proposal
from protocol.angles import TWO_PI, wrap_f
from protocol.scenario import PFParams

FloatArray = NDArray[np.float64]

__all__ = ["GaussianSum"]

_add, _subtract, _multiply, _divide = np.add, np.subtract, np.multiply, np.divide
_rint, _log, _arctan2, _matmul = np.rint, np.log, np.arctan2, np.matmul


class GaussianSum(Proposal):
    """Kernels N(x_i, P) with one shared P (module docstring); prior_split in (0, 1] is the share
    of the prior covariance the particle spread carries, the kernels carry 1 - prior_split."""

    name = "gaussian_sum"

    def __init__(self, particles: ParticleSet, params: PFParams, landmarks_xy: FloatArray, lm_list: list,
                 rng: np.random.Generator, prior_split: float) -> None:
        super().__init__(particles, params, landmarks_xy, lm_list, rng, prior_split)
        self.particle_share = prior_split
        self.P = np.diag((1.0 - prior_split) * np.asarray(params.init_std, dtype=np.float64) ** 2)
        self._bufs: dict = {}  # work arrays of the general update (see _work)
        self._lmT = np.ascontiguousarray(landmarks_xy.T)[:, :, None]  # (2, K, 1)
        self._k2 = None  # the K = 2 kernel (_kernel2_for), made at its first use

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_k2"] = None  # holds views of the particle store: a copy makes its own
        return state

    def predict(self, chord: float, dth: float) -> None:
        ps = self.ps
        xy, th, cs, cos_t, sin_t, tmp, tmp0, tmp1 = ps.pred_views
        mc = ps.mean_cache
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
            cm, sm = (cs @ ps.w).tolist()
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
        p00, p01, p02, p11, p12, p22 = self.p6
        q0, q1, q2 = self.q_list
        a0, a1 = p02 + f0 * p22, p12 + f1 * p22  # (F P)[0:2, 2]
        self.p6 = (p00 + f0 * p02 + f0 * a0 + q0, p01 + f0 * p12 + f1 * a0, a0,
                   p11 + f1 * p12 + f1 * a1 + q1, a1, p22 + q2)
        self._P_arr = None
        # The weighted mean moves by chord * (sum w cos mid, sum w sin mid) from the last one.
        if mc is None:
            mx, my = (xy @ ps.w).tolist()
        else:
            mx, my = mc[0] + chord * cm, mc[1] + chord * sm
        ps.mean_cache = (mx, my, wrap_f(math.atan2(sm, cm) + 0.5 * dth), None, None)
        ps.mean_vec = None

    def update(self, zl: list, lm: FloatArray, lml: list) -> FloatArray:
        """K = 2 bearings and N <= block: the K = 2 kernel (_kernel2_for), else kernel_update."""
        ps = self.ps
        if len(lml) != 2 or ps.n > self.block:
            return self.kernel_update(zl, lm, lml)
        kernel = self._k2
        if kernel is None:
            kernel = self._k2 = _kernel2_for(ps.X, self.landmarks_xy if self.k == 2 else None, self.lm_list,
                                             self.r_var)
        mc = ps.mean_cache if ps.mean_cache is not None else ps.mean3()
        ll = kernel(zl, lml, self.p6)
        self._shared_update(mc[0], mc[1], lm, lml)
        return ll

    # Above this many particles the Gaussian-sum update runs over blocks of particles, so that its
    # ~25 elementwise passes stay in cache (at N = 50,000 the full-width work arrays are ~15 MB).
    block = 8192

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
                "ll": np.empty(self.ps.n),
            }
        return b

    def kernel_update(self, zl: list, lm: FloatArray, lml: list) -> FloatArray:
        """Gaussian-sum update, the general case (``update`` sends K = 2 in one block to the K = 2
        kernel, which gives the same numbers): EKF step of every kernel mean with the shared P.

        Per particle i and landmark j: H_ij = [a, b, -1] = [dy / r^2, -dx / r^2, -1], G_ij = P H_ij^T
        (one matmul for all i, j), S_i = [H_ij . G_il] + R, x_i += sum_j G_ij (S_i^-1 nu_i)_j.
        Returns log N(nu_i; 0, S_i) (N,) up to a constant. Work arrays are preallocated; large N
        runs in blocks of ``block`` particles (every step is elementwise in i).
        """
        kk = len(lml)
        ps = self.ps
        mc = ps.mean_cache if ps.mean_cache is not None else ps.mean3()
        mx, my = mc[0], mc[1]
        n = ps.n
        m = n if n <= self.block else self.block
        p00, p01, p02, p11, p12, p22 = self.p6
        # H is stored as [dy, dx] / r^2 (one divide, no negation); PD = P diag(1, -1, 1) maps it to P H^T.
        PD = np.array(((p00, -p01, p02), (p01, -p11, p12), (p02, -p12, p22)))
        zc = np.array(zl)[:, None]
        lmT = self._lmT if lm is self.landmarks_xy else lm.T[:, :, None]
        b = self._work(kk, m)
        ll = b["ll"]
        if m == n:
            self._kernel_block(ps.X, zc, lmT, PD, b, ll)
        else:
            for i0 in range(0, n, m):
                i1 = min(n, i0 + m)
                bl = b if i1 - i0 == m else self._work(kk, i1 - i0)  # the last block may be shorter
                self._kernel_block(ps.X[:, i0:i1], zc, lmT, PD, bl, ll[i0:i1])
        self._shared_update(mx, my, lm, lml)
        return ll

    def _kernel_block(self, X: FloatArray, zc: FloatArray, lmT: FloatArray, PD: FloatArray, b: dict,
                      ll: FloatArray) -> FloatArray:
        """kernel_update on one block of particles X (3, m) (a view, moved in place); writes ll (m,)."""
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
        np.multiply(nu, INV_TWO_PI, out=t)  # wrap with one rint
        np.rint(t, out=t)
        t *= TWO_PI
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
            p00, p01, p02, p11, p12, p22 = self.p6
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
            self.p6 = (p00 - (g00 * u0 + g10 * v0), p01 - (g00 * u1 + g10 * v1), p02 - (g00 * u2 + g10 * v2),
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



def _kernel2_for(X: FloatArray, landmarks_xy: FloatArray | None, lm_list: list, r_var: float):
    """The K = 2 Gaussian-sum kernel update over all N particles X (3, N) (a view of the particle
    store, moved in place): a function kernel(zl, lml, p6) -> log-likelihoods (N,) up to a constant,
    for bearings zl (2 floats) of landmarks lml ((2, 2) lists; `lm_list`, the filter's own, selects
    the precomputed constants of `landmarks_xy` (2, 2), None unless the filter has K = 2) and the
    shared kernel covariance p6 = (p00, p01, p02, p11, p12, p22).

    The arithmetic of GaussianSum._kernel_block in the same order (bit for bit, tested), written as
    per-row ufunc calls: every array a call sees is contiguous and of the same shape as the others,
    or a scalar, so numpy runs its plain loop, not the broadcasting iterator (which costs several
    times more per call at this size); the work arrays and every view of them are made here, once,
    and the kernel reads them as closure variables (as cheap as locals); constants are 0-d arrays
    (cheaper operands than Python floats); ufuncs take a positional out (kwargs cost more per call),
    in-place a -= b as sub(a, b, a).
    """
    n = X.shape[1]
    x, y, th = X[0], X[1], X[2]
    D = np.empty((2, 2, n))  # landmark - particle: D[0] = dx, D[1] = dy, (2 landmarks, N) each
    DX, DY = D[0], D[1]
    dx0, dx1, dy0, dy1 = D[0, 0], D[0, 1], D[1, 0], D[1, 1]
    T2 = np.empty((2, 2, n))  # dx^2, dy^2
    T2x, T2y = T2[0], T2[1]
    r2 = np.empty((2, n))  # squared range per landmark
    H = np.empty((3, 2, n))  # H_ij stored as (dy, dx) / r^2, -1 (the sign of row 1 goes into PD)
    H[2] = -1.0  # the heading column of every H_ij, never overwritten
    H0, H1, H00, H10 = H[0], H[1], H[0, 0], H[1, 0]
    Hf = H.reshape(3, 2 * n)
    G = np.empty((3, 2, n))  # G_ij = P H_ij^T, then G_ij c_ij
    Gf = G.reshape(3, 2 * n)
    G0, G1, G2 = G[0], G[1], G[2]
    G00, G01, G10, G11, G20, G21 = G[0, 0], G[0, 1], G[1, 0], G[1, 1], G[2, 0], G[2, 1]
    nu, t, Sd, c = np.empty((2, n)), np.empty((2, n)), np.empty((2, n)), np.empty((2, n))
    nu0, nu1 = nu  # innovations
    t0, t1 = t  # scratch
    Sd0, Sd1 = Sd  # S_00, S_11
    c0, c1 = c  # S^-1 nu
    s01, det, ll = np.empty(n), np.empty(n), np.empty(n)  # S_01, det S then log det S, log-likelihood
    PD = np.empty((3, 3))  # P diag(1, -1, 1): maps H as stored to P H^T
    two_pi, inv_two_pi, r_var0, m_half = (np.array(v) for v in (TWO_PI, INV_TWO_PI, r_var, -0.5))
    (a0, b0), (a1, b1) = landmarks_xy.tolist() if landmarks_xy is not None else ((0.0, 0.0), (0.0, 0.0))
    L0x, L0y, L1x, L1y = (np.array(v) for v in (a0, b0, a1, b1))  # the filter's own landmarks

    def kernel(zl: list, lml: list, p6: tuple) -> FloatArray:
        if lml is lm_list:
            l0x, l0y, l1x, l1y = L0x, L0y, L1x, L1y
        else:
            (l0x, l0y), (l1x, l1y) = lml
        z0, z1 = zl
        p00, p01, p02, p11, p12, p22 = p6
        # Nine scalar stores: cheaper than any sequence-to-array path, cold or hot.
        PD[0, 0], PD[0, 1], PD[0, 2] = p00, -p01, p02
        PD[1, 0], PD[1, 1], PD[1, 2] = p01, -p11, p12
        PD[2, 0], PD[2, 1], PD[2, 2] = p02, -p12, p22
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
        _add(Sd, r_var0, Sd)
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
        return ll

    return kernel
