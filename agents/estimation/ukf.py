"""Pure: unscented Kalman filter on the follower's relative state s = [rho, phi, alpha].

Model (agents/estimation/relative_model.py, reading 1):

    s(k+1) = F(s(k), u1(k), u2(k), dt) + w,   w ~ N(0, Q),  Q = diag(q)   per step
    y(k)   = [phi, alpha] + n,                n ~ N(0, R),  R = diag(r)   (rad^2)

F is the exact arc map (default) or the paper's Euler step (Eq. 32).

The filter is filterpy's ``UnscentedKalmanFilter`` with ``MerweScaledSigmaPoints`` (n = 3,
2n + 1 = 7 points), written with numpy over all sigma points at once. Same algorithm, same order
of operations, so tests/unit/test_ukf.py can hold it to filterpy (with the same hooks) to ~1e-9
over many steps:

    lambda = a^2 (n + kappa) - n,  Wm0 = lambda / (n + lambda),
    Wc0 = Wm0 + 1 - a^2 + beta,    Wm_i = Wc_i = 1 / (2 (n + lambda))
    chi = [x, x + U_k, x - U_k],   U = chol((n + lambda) P) (upper; U_k its rows)

predict: chi_f = F(chi);  x- = mean(chi_f);  P- = sum Wc_i r_i r_i^T + Q, r_i = res_x(chi_f_i, x-);
         then, as filterpy does, chi_f is redrawn from (x-, P-) for the update.
update:  Y = h(chi_f);  z^ = mean_z(Y);  S = sum Wc_i e_i e_i^T + R, e_i = wrap(Y_i - z^);
         Pxz = sum Wc_i r_i e_i^T;  K = Pxz S^-1;  x+ = x- (+) K wrap(z - z^);  P+ = P- - K S K^T.

Angles: residuals res_x, res_z wrap their angle components; means of angle components are circular
(atan2 of the weighted sums of sin and cos, which also works with the negative Wm0); the state
addition (+) wraps phi, alpha and holds rho >= RHO_FLOOR_M (the guard rho > 0). These are exactly
the x_mean_fn / residual_x / z_mean_fn / residual_z / state_add hooks handed to filterpy in the test
(`filterpy_hooks()`).

Beyond filterpy: if P stops being positive definite (possible with the negative Wc0 of small-alpha
points when the model is strongly nonlinear across them, e.g. a wide rho spread near the floor), it
is symmetrised and its eigenvalues lifted before the next factorisation (`repairs` counts this).
It never triggers in the filterpy comparison.

Known limit: rho enters phi' as 1/rho. With a wide prior on rho (the paper's P = 1.13 m^2 on a
0.45 m guess) and R matched to a 0.02 rad sensor, an update can throw rho far off in the noisy
world and the loop runs away; docs/follower.md has the numbers. A log-range state would remove it.

Units: rho in m, angles in rad, dt in s, Q per step, R in rad^2.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from agents.estimation.relative_model import RHO_FLOOR_M, step_euler, step_exact, wrap
from protocol.scenario import UKFParams

FloatArray = NDArray[np.float64]

__all__ = ["RelativeUKF", "filterpy_hooks", "state_mean", "z_mean", "residual_x", "residual_z", "state_add"]

_N = 3
_NZ = 2


# ---- hooks (shared with the filterpy oracle in the tests) -----------------------------------------


def state_mean(sigmas: FloatArray, Wm: FloatArray) -> FloatArray:
    """Weighted mean of (2n+1, 3) sigma states: linear for rho, circular for phi and alpha."""
    x = np.empty(_N)
    x[0] = Wm @ sigmas[:, 0]
    ang = sigmas[:, 1:]
    x[1:] = np.arctan2(Wm @ np.sin(ang), Wm @ np.cos(ang))
    return x


def z_mean(sigmas: FloatArray, Wm: FloatArray) -> FloatArray:
    """Circular weighted mean of (2n+1, 2) predicted outputs [phi, alpha]."""
    return np.arctan2(Wm @ np.sin(sigmas), Wm @ np.cos(sigmas))


def residual_x(a: FloatArray, b: FloatArray) -> FloatArray:
    """a - b with the angle components (1, 2) wrapped; a (3,) or (N, 3)."""
    d = np.subtract(a, b)
    d[..., 1:] = wrap(d[..., 1:])
    return d


def residual_z(a: FloatArray, b: FloatArray) -> FloatArray:
    """wrap(a - b) for outputs [phi, alpha]."""
    return wrap(np.subtract(a, b))


def state_add(x: FloatArray, dx: FloatArray) -> FloatArray:
    """x + dx with phi, alpha wrapped and rho held >= RHO_FLOOR_M."""
    y = np.add(x, dx)
    y[1:] = wrap(y[1:])
    if y[0] < RHO_FLOOR_M:
        y[0] = RHO_FLOOR_M
    return y


def filterpy_hooks() -> dict:
    """Keyword arguments for filterpy.kalman.UnscentedKalmanFilter that make it this filter."""
    return dict(x_mean_fn=state_mean, z_mean_fn=z_mean, residual_x=residual_x,
                residual_z=residual_z, state_add=state_add)


# ---- the filter -----------------------------------------------------------------------------------


def _vec(a, n: int, name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr}")
    return arr


class RelativeUKF:
    """UKF over s = [rho (m), phi (rad), alpha (rad)] from outputs y = [phi, alpha] (rad).

    params: UKFParams (q (3,) per-step process variances, r (2,) measurement variances, Merwe
            alpha/beta/kappa; p0 is used by callers that build P0 from it).
    s0: (3,) initial state; P0: (3, 3) or (3,) (diagonal) initial covariance.
    model: "exact" (closed-form arcs, default) or "euler" (Eq. 32).

    ``x`` (3,) and ``P`` (3, 3) are the current estimate (read-only views; copy to keep).
    """

    def __init__(self, params: UKFParams, s0: FloatArray, P0: FloatArray, *, model: str = "exact") -> None:
        if model not in ("exact", "euler"):
            raise ValueError(f"model must be 'exact' or 'euler', got {model!r}")
        self._fx = step_exact if model == "exact" else step_euler
        self.model = model
        self.params = params
        x = _vec(s0, _N, "s0").copy()
        x[1:] = wrap(x[1:])
        x[0] = max(x[0], RHO_FLOOR_M)
        P = np.asarray(P0, dtype=np.float64)
        if P.shape == (_N,):
            P = np.diag(P)
        if P.shape != (_N, _N):
            raise ValueError(f"P0 must have shape (3, 3) or (3,), got {P.shape}")
        self._x = x
        self._P = P.copy()
        self.Q = np.diag(_vec(params.q, _N, "UKFParams.q"))
        self.R = np.diag(_vec(params.r, _NZ, "UKFParams.r"))
        a, b, k = float(params.alpha), float(params.beta), float(params.kappa)
        lam = a * a * (_N + k) - _N
        if not (_N + lam) > 0:
            raise ValueError(f"Merwe points need n + lambda > 0, got {_N + lam} (alpha={a}, kappa={k})")
        self._scale = _N + lam
        c = 0.5 / (_N + lam)
        self.Wm = np.full(2 * _N + 1, c)
        self.Wc = np.full(2 * _N + 1, c)
        self.Wm[0] = lam / (_N + lam)
        self.Wc[0] = lam / (_N + lam) + (1.0 - a * a + b)
        self.repairs = 0  # how many times P had to be made positive definite again
        Lc, self._P = self._factor(self._P)
        self._sigmas_f = self._points(self._x, Lc)

    # -- state -------------------------------------------------------------------------------------
    @property
    def x(self) -> FloatArray:
        v = self._x.view()
        v.flags.writeable = False
        return v

    @property
    def P(self) -> FloatArray:
        v = self._P.view()
        v.flags.writeable = False
        return v

    @property
    def sigmas_f(self) -> FloatArray:
        """(7, 3) sigma points the next update uses."""
        return self._sigmas_f

    # -- sigma points -------------------------------------------------------------------------------
    def _factor(self, P: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Lower Cholesky factor of (n + lambda) P, and the P it factors.

        If P has lost positive definiteness (the negative Wc0 of small-alpha Merwe points can do
        that when the model is strongly nonlinear across the points, e.g. rho near its floor), it
        is symmetrised and its eigenvalues lifted to >= 1e-9 first; the repaired P is returned so
        the filter carries it on. Never triggered in normal operation (then this is filterpy's
        cholesky exactly).
        """
        s = self._scale
        (a00, _, _), (a10, a11, _), (a20, a21, a22) = P.tolist()
        # 3 x 3 Cholesky of s P (lower triangle, as LAPACK's potrf reads it) in scalar floats:
        # a third of the cost of np.linalg.cholesky at this size.
        d0 = s * a00
        if d0 > 0.0:
            l00 = math.sqrt(d0)
            l10, l20 = s * a10 / l00, s * a20 / l00
            d1 = s * a11 - l10 * l10
            if d1 > 0.0:
                l11 = math.sqrt(d1)
                l21 = (s * a21 - l20 * l10) / l11
                d2 = s * a22 - l20 * l20 - l21 * l21
                if d2 > 0.0 and math.isfinite(d2):
                    return np.array([[l00, 0.0, 0.0], [l10, l11, 0.0], [l20, l21, math.sqrt(d2)]]), P
        Ps = 0.5 * (P + P.T)
        w, V = np.linalg.eigh(np.nan_to_num(Ps, nan=0.0, posinf=1e6, neginf=-1e6))
        Ps = (V * np.maximum(w, 1e-9)) @ V.T
        self.repairs += 1
        return np.linalg.cholesky(self._scale * Ps), Ps

    def sigma_points(self, x: FloatArray, P: FloatArray) -> FloatArray:
        """(2n+1, n) Merwe points [x, x + U_k, x - U_k], U = upper Cholesky of (n + lambda) P."""
        Lc, _ = self._factor(P)
        return self._points(x, Lc)

    @staticmethod
    def _points(x: FloatArray, Lc: FloatArray) -> FloatArray:
        U = Lc.T  # rows of the upper factor = columns of the lower one
        sig = np.empty((2 * _N + 1, _N))
        sig[0] = x
        sig[1:_N + 1] = x + U
        sig[_N + 1:] = x - U
        return sig

    # -- filter steps -------------------------------------------------------------------------------
    def predict(self, u1: tuple[float, float], u2: tuple[float, float], dt_s: float) -> None:
        """Propagate over dt_s (s) with leader input u1 = (v1, w1) and own input u2 = (v2, w2)."""
        if not (dt_s >= 0 and math.isfinite(dt_s)):
            raise ValueError(f"dt_s must be finite and >= 0, got {dt_s}")
        Lc, self._P = self._factor(self._P)
        sf = self._fx(self._points(self._x, Lc), u1, u2, dt_s)
        x = state_mean(sf, self.Wm)
        d = sf - x
        d[:, 1:] = wrap(d[:, 1:])
        P = (d.T * self.Wc) @ d + self.Q
        Lc, P = self._factor(P)
        self._x, self._P = x, P
        self._sigmas_f = self._points(x, Lc)

    def update(self, z: FloatArray) -> None:
        """Correct with a measurement z = (phi, alpha) (rad), shape (2,)."""
        z = _vec(z, _NZ, "z")
        sf = self._sigmas_f
        Y = sf[:, 1:3]
        zp = z_mean(Y, self.Wm)
        e = wrap(Y - zp)
        eW = e.T * self.Wc
        S = eW @ e + self.R
        dx = sf - self._x
        dx[:, 1:] = wrap(dx[:, 1:])
        Pxz = (dx.T * self.Wc) @ e
        # S^-1 of the 2 x 2 innovation covariance in closed form (np.linalg.inv costs ~5 us here).
        a, b, c, d = S[0, 0], S[0, 1], S[1, 0], S[1, 1]
        det = a * d - b * c
        Si = np.array([[d, -b], [-c, a]]) / det
        K = Pxz @ Si
        y = wrap(z - zp)
        self._x = state_add(self._x, K @ y)
        self._P = self._P - K @ S @ K.T
        self.innovation = y
        self.S = S
