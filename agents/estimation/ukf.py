"""Pure: unscented Kalman filter on the follower's relative state s = [rho, phi, alpha].

Model (agents/estimation/relative_model.py, reading 1):

    s(k+1) = F(s(k), u1(k), u2(k), dt) + w,   w ~ N(0, Q),  Q = diag(q)   per step
    y(k)   = [phi, alpha] + n,                n ~ N(0, R),  R = diag(r)   (rad^2)

F is the exact arc map (default) or the paper's Euler step (Eq. 32).

The filter is filterpy's ``UnscentedKalmanFilter`` with ``MerweScaledSigmaPoints`` (n = 3,
2n + 1 = 7 points). Same algorithm, so tests/unit/test_ukf.py can hold it to filterpy (with the
same hooks) to ~1e-9 over many steps:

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

Implementation: predict and update run in plain Python floats (``math``, tuples), not numpy: at
3 states, 7 points and 2 outputs numpy's per-call overhead (larger still with cold caches, as in
the deployed follower) was most of the cost (figures: docs/follower.md). The state, covariance and sigma points are held as
float tuples; ``x``, ``P``, ``sigmas_f``, ``innovation`` and ``S`` are numpy arrays built on first
read after a step. The module-level hooks stay vectorised numpy (filterpy calls them with arrays).
The positive-definiteness repair stays numpy (it never runs normally).

Units: rho in m, angles in rad, dt in s, Q per step, R in rad^2.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from agents.estimation.relative_model import RHO_FLOOR_M, _pair, step_euler_points, step_exact_points
from protocol.angles import wrap, wrap_f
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


def _readonly(a: FloatArray) -> FloatArray:
    a.flags.writeable = False
    return a


_isfinite = math.isfinite

# A 3 x 3 matrix is a row-major 9-tuple (p00, p01, p02, p10, ..., p22); a lower Cholesky factor
# is the 6-tuple (l00, l10, l11, l20, l21, l22).


class RelativeUKF:
    """UKF over s = [rho (m), phi (rad), alpha (rad)] from outputs y = [phi, alpha] (rad).

    params: UKFParams (q (3,) per-step process variances, r (2,) measurement variances, Merwe
            alpha/beta/kappa; p0 is used by callers that build P0 from it).
    s0: (3,) initial state; P0: (3, 3) or (3,) (diagonal) initial covariance.
    model: "exact" (closed-form arcs, default) or "euler" (Eq. 32).

    ``x`` (3,) and ``P`` (3, 3) are the current estimate (read-only arrays; copy to keep);
    ``x_tuple`` and ``P_tuple`` (row-major) are the same as float tuples.
    """

    def __init__(self, params: UKFParams, s0: FloatArray, P0: FloatArray, *, model: str = "exact") -> None:
        if model not in ("exact", "euler"):
            raise ValueError(f"model must be 'exact' or 'euler', got {model!r}")
        self._fx = step_exact_points if model == "exact" else step_euler_points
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
        self.Q = np.diag(_vec(params.q, _N, "UKFParams.q"))
        self.R = np.diag(_vec(params.r, _NZ, "UKFParams.r"))
        self._q = tuple(float(v) for v in np.diag(self.Q))
        self._r = tuple(float(v) for v in np.diag(self.R))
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
        self._wm0, self._wc0, self._wi = float(self.Wm[0]), float(self.Wc[0]), float(c)
        self.repairs = 0  # how many times P had to be made positive definite again
        self._xt: tuple[float, float, float] = tuple(x.tolist())
        self._Pt: tuple[float, ...] = tuple(P.ravel().tolist())
        self._x_arr = self._P_arr = self._sf_arr = None
        L, self._Pt = self._factor(self._Pt)
        self._sf = self._points(self._xt, L)
        self._y: tuple[float, float] | None = None
        self._St: tuple[float, float, float, float] | None = None
        self._y_arr = self._S_arr = None

    # -- state (numpy views of the float tuples, built on first read) -------------------------------
    @property
    def x(self) -> FloatArray:
        v = self._x_arr
        if v is None:
            v = self._x_arr = _readonly(np.array(self._xt))
        return v

    @property
    def P(self) -> FloatArray:
        v = self._P_arr
        if v is None:
            v = self._P_arr = _readonly(np.array(self._Pt).reshape(_N, _N))
        return v

    @property
    def x_tuple(self) -> tuple[float, float, float]:
        """x as three floats (rho, phi, alpha), without building an array."""
        return self._xt

    @property
    def P_tuple(self) -> tuple[float, ...]:
        """P as nine floats, row-major, without building an array."""
        return self._Pt

    @property
    def sigmas_f(self) -> FloatArray:
        """(7, 3) sigma points the next update uses."""
        v = self._sf_arr
        if v is None:
            v = self._sf_arr = _readonly(np.array(self._sf))
        return v

    @property
    def innovation(self) -> FloatArray:
        """(2,) wrap(z - z^) of the last update (rad)."""
        if self._y is None:
            raise AttributeError("innovation is set by the first update")
        v = self._y_arr
        if v is None:
            v = self._y_arr = _readonly(np.array(self._y))
        return v

    @property
    def S(self) -> FloatArray:
        """(2, 2) innovation covariance of the last update (rad^2)."""
        if self._St is None:
            raise AttributeError("S is set by the first update")
        v = self._S_arr
        if v is None:
            v = self._S_arr = _readonly(np.array(self._St).reshape(_NZ, _NZ))
        return v

    # The raw state as arrays, assignable (tests poke a broken P in through _P).
    @property
    def _x(self) -> FloatArray:
        return np.array(self._xt)

    @_x.setter
    def _x(self, value) -> None:
        self._xt = tuple(float(v) for v in np.asarray(value, dtype=np.float64).reshape(_N))
        self._x_arr = None

    @property
    def _P(self) -> FloatArray:
        return np.array(self._Pt).reshape(_N, _N)

    @_P.setter
    def _P(self, value) -> None:
        self._Pt = tuple(float(v) for v in np.asarray(value, dtype=np.float64).reshape(_N * _N))
        self._P_arr = None

    # -- sigma points -------------------------------------------------------------------------------
    def _factor(self, P: tuple[float, ...]) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Lower Cholesky factor of (n + lambda) P, and the P it factors (9-tuples / 6-tuple).

        If P has lost positive definiteness (the negative Wc0 of small-alpha Merwe points can do
        that when the model is strongly nonlinear across the points, e.g. rho near its floor), it
        is symmetrised and its eigenvalues lifted to >= 1e-9 first; the repaired P is returned so
        the filter carries it on. Never triggered in normal operation (then this is filterpy's
        cholesky exactly, reading the lower triangle as LAPACK's potrf does).
        """
        s = self._scale
        d0 = s * P[0]
        if d0 > 0.0:
            l00 = math.sqrt(d0)
            l10, l20 = s * P[3] / l00, s * P[6] / l00
            d1 = s * P[4] - l10 * l10
            if d1 > 0.0:
                l11 = math.sqrt(d1)
                l21 = (s * P[7] - l20 * l10) / l11
                d2 = s * P[8] - l20 * l20 - l21 * l21
                if d2 > 0.0 and _isfinite(d2):
                    return (l00, l10, l11, l20, l21, math.sqrt(d2)), P
        Pa = np.array(P).reshape(_N, _N)
        Ps = 0.5 * (Pa + Pa.T)
        w, V = np.linalg.eigh(np.nan_to_num(Ps, nan=0.0, posinf=1e6, neginf=-1e6))
        Ps = (V * np.maximum(w, 1e-9)) @ V.T
        self.repairs += 1
        Lc = np.linalg.cholesky(s * Ps)
        return (float(Lc[0, 0]), float(Lc[1, 0]), float(Lc[1, 1]), float(Lc[2, 0]), float(Lc[2, 1]),
                float(Lc[2, 2])), tuple(Ps.ravel().tolist())

    def sigma_points(self, x: FloatArray, P: FloatArray) -> FloatArray:
        """(2n+1, n) Merwe points [x, x + U_k, x - U_k], U = upper Cholesky of (n + lambda) P."""
        L, _ = self._factor(tuple(float(v) for v in np.asarray(P, dtype=np.float64).reshape(_N * _N)))
        xt = tuple(float(v) for v in np.asarray(x, dtype=np.float64).reshape(_N))
        return np.array(self._points(xt, L))

    @staticmethod
    def _points(x: tuple[float, float, float], L: tuple[float, ...]) -> list[tuple[float, float, float]]:
        """[x, x + U_0, x + U_1, x + U_2, x - U_0, x - U_1, x - U_2]; U_k = column k of L."""
        x0, x1, x2 = x
        l00, l10, l11, l20, l21, l22 = L
        return [(x0, x1, x2),
                (x0 + l00, x1 + l10, x2 + l20), (x0, x1 + l11, x2 + l21), (x0, x1, x2 + l22),
                (x0 - l00, x1 - l10, x2 - l20), (x0, x1 - l11, x2 - l21), (x0, x1, x2 - l22)]

    # -- filter steps -------------------------------------------------------------------------------
    def predict(self, u1: tuple[float, float], u2: tuple[float, float], dt_s: float) -> None:
        """Propagate over dt_s (s) with leader input u1 = (v1, w1) and own input u2 = (v2, w2)."""
        if not (dt_s >= 0 and _isfinite(dt_s)):
            raise ValueError(f"dt_s must be finite and >= 0, got {dt_s}")
        u1 = _pair(u1, "u1")
        u2 = _pair(u2, "u2")
        L, self._Pt = self._factor(self._Pt)
        sf = self._fx(self._points(self._xt, L), u1, u2, dt_s)
        cos, sin, atan2 = math.cos, math.sin, math.atan2
        wm0, wc0, wi = self._wm0, self._wc0, self._wi
        # mean: linear in rho, circular in phi and alpha
        (r0, p0, a0), *rest = sf
        sr = sc1 = ss1 = sc2 = ss2 = 0.0
        for r, p, a in rest:
            sr += r
            sc1 += cos(p)
            ss1 += sin(p)
            sc2 += cos(a)
            ss2 += sin(a)
        x0 = wm0 * r0 + wi * sr
        x1 = atan2(wm0 * sin(p0) + wi * ss1, wm0 * cos(p0) + wi * sc1)
        x2 = atan2(wm0 * sin(a0) + wi * ss2, wm0 * cos(a0) + wi * sc2)
        # covariance: sum Wc_i d_i d_i^T + Q, d_i = res_x(chi_f_i, x)
        d0 = r0 - x0
        d1 = wrap_f(p0 - x1)
        d2 = wrap_f(a0 - x2)
        s00 = s10 = s11 = s20 = s21 = s22 = 0.0
        for r, p, a in rest:
            e0 = r - x0
            e1 = wrap_f(p - x1)
            e2 = wrap_f(a - x2)
            s00 += e0 * e0
            s10 += e1 * e0
            s11 += e1 * e1
            s20 += e2 * e0
            s21 += e2 * e1
            s22 += e2 * e2
        q0, q1, q2 = self._q
        p10 = wc0 * (d1 * d0) + wi * s10
        p20 = wc0 * (d2 * d0) + wi * s20
        p21 = wc0 * (d2 * d1) + wi * s21
        P = (wc0 * (d0 * d0) + wi * s00 + q0, p10, p20,
             p10, wc0 * (d1 * d1) + wi * s11 + q1, p21,
             p20, p21, wc0 * (d2 * d2) + wi * s22 + q2)
        L, P = self._factor(P)
        x = (x0, x1, x2)
        self._xt, self._Pt = x, P
        self._sf = self._points(x, L)
        self._x_arr = self._P_arr = self._sf_arr = None

    def predict_gap(self, inputs, dt_s: float, u1_sd: tuple[float, float], hold_steps: int = 0) -> int:
        """Predict across a gap, one :meth:`predict` per entry of ``inputs`` = [(u1, u2, known)];
        returns how many steps had an unknown leader input (``known`` False: u1 is a guess).

        A guessed u1 is wrong by an offset the filter cannot see, and white process noise is the
        wrong model for it: the leader kept to commands it did not hear, so the offset persists.
        It is modelled as one offset over all the unknown steps plus, if ``hold_steps`` > 0, one
        more per run of ``hold_steps`` of them (the leader's command may have changed in the gap;
        at most 8 runs, longer for a long gap), each with sd ``u1_sd`` = (v, w) in (m/s, rad/s),
        independent. Each offset's effect is added to P: the mean is propagated from the start of
        the gap with the offset at +sd and at -sd on its steps, c = (s+ - s-)/2 (angles wrapped),
        P += c c^T. The mean is the guess's. ``u1_sd`` (0, 0), or every step known: exactly the
        plain predictions."""
        steps = [(_pair(u1, "u1"), _pair(u2, "u2"), bool(k)) for u1, u2, k in inputs]
        sv, sw = float(u1_sd[0]), float(u1_sd[1])
        if not (sv >= 0.0 and sw >= 0.0 and _isfinite(sv) and _isfinite(sw)):
            raise ValueError(f"u1_sd must be two finite values >= 0, got {u1_sd}")
        unknown = [i for i, (_, _, k) in enumerate(steps) if not k]
        x0 = self._xt
        for u1, u2, _ in steps:
            self.predict(u1, u2, dt_s)
        if not unknown or (sv == 0.0 and sw == 0.0):
            return len(unknown)
        # offset i's steps: group[i] (a set of step indices); runs of hold_steps, at most 8
        groups = [set(unknown)]
        if hold_steps > 0:
            run = max(int(hold_steps), math.ceil(len(unknown) / 8))
            groups += [set(unknown[i:i + run]) for i in range(0, len(unknown), run)]
        offsets = [(d, sign) for d in ((sv, 0.0), (0.0, sw)) if d != (0.0, 0.0) for sign in (1.0, -1.0)]
        # one propagated state per (group, offset); at each step the states sharing an input are
        # propagated in one call
        states = [x0] * (len(groups) * len(offsets))
        fx = self._fx
        for i, ((v1, w1), u2, _) in enumerate(steps):
            plain = [n for n in range(len(states)) if i not in groups[n // len(offsets)]]
            if plain:
                for n, sn in zip(plain, fx([states[n] for n in plain], (v1, w1), u2, dt_s)):
                    states[n] = sn
            if len(plain) < len(states):
                for o, ((dv, dw), sign) in enumerate(offsets):
                    idx = [n for n in range(o, len(states), len(offsets)) if i in groups[n // len(offsets)]]
                    if idx:
                        u = (v1 + sign * dv, w1 + sign * dw)
                        for n, sn in zip(idx, fx([states[n] for n in idx], u, u2, dt_s)):
                            states[n] = sn
        P = list(self._Pt)
        for n in range(0, len(states), 2):  # offsets come in (+sd, -sd) pairs
            (ra, pa, aa), (rb, pb, ab) = states[n], states[n + 1]
            c = (0.5 * (ra - rb), 0.5 * wrap_f(pa - pb), 0.5 * wrap_f(aa - ab))
            for r in range(_N):
                for q in range(_N):
                    P[r * _N + q] += c[r] * c[q]
        L, Pt = self._factor(tuple(P))
        self._Pt = Pt
        self._sf = self._points(self._xt, L)
        self._x_arr = self._P_arr = self._sf_arr = None
        return len(unknown)

    def update(self, z: FloatArray) -> None:
        """Correct with a measurement z = (phi, alpha) (rad), shape (2,)."""
        if type(z) is np.ndarray and z.shape == (2,) and z.dtype == np.float64:
            z0, z1 = z.tolist()
        elif type(z) is tuple and len(z) == 2 and type(z[0]) is float and type(z[1]) is float:
            z0, z1 = z
        else:
            z0, z1 = _vec(z, _NZ, "z").tolist()
        if not (_isfinite(z0) and _isfinite(z1)):
            _vec(z, _NZ, "z")  # raises with the message naming z
        cos, sin, atan2 = math.cos, math.sin, math.atan2
        wm0, wc0, wi = self._wm0, self._wc0, self._wi
        sf = self._sf
        (_, p0, a0), *rest = sf
        # z^ = circular mean of the points' (phi, alpha)
        sc1 = ss1 = sc2 = ss2 = 0.0
        for _, p, a in rest:
            sc1 += cos(p)
            ss1 += sin(p)
            sc2 += cos(a)
            ss2 += sin(a)
        zp0 = atan2(wm0 * sin(p0) + wi * ss1, wm0 * cos(p0) + wi * sc1)
        zp1 = atan2(wm0 * sin(a0) + wi * ss2, wm0 * cos(a0) + wi * sc2)
        # S = sum Wc_i e_i e_i^T + R,  Pxz = sum Wc_i dx_i e_i^T;  e_i = res_z(Y_i, z^), dx_i = res_x(chi_i, x)
        x0, x1, x2 = self._xt
        r = sf[0][0]
        e0 = wrap_f(p0 - zp0)
        e1 = wrap_f(a0 - zp1)
        d0 = r - x0
        d1 = wrap_f(p0 - x1)
        d2 = wrap_f(a0 - x2)
        w00, w01, w11 = e0 * e0, e0 * e1, e1 * e1  # point 0 (weight Wc0)
        c00, c01, c10, c11, c20, c21 = d0 * e0, d0 * e1, d1 * e0, d1 * e1, d2 * e0, d2 * e1
        t00 = t01 = t11 = u00 = u01 = u10 = u11 = u20 = u21 = 0.0  # points 1..6 (weight Wc_i)
        for r, p, a in rest:
            e0 = wrap_f(p - zp0)
            e1 = wrap_f(a - zp1)
            d0 = r - x0
            d1 = wrap_f(p - x1)
            d2 = wrap_f(a - x2)
            t00 += e0 * e0
            t01 += e0 * e1
            t11 += e1 * e1
            u00 += d0 * e0
            u01 += d0 * e1
            u10 += d1 * e0
            u11 += d1 * e1
            u20 += d2 * e0
            u21 += d2 * e1
        r0, r1 = self._r
        S00 = wc0 * w00 + wi * t00 + r0
        S01 = wc0 * w01 + wi * t01
        S11 = wc0 * w11 + wi * t11 + r1
        X00 = wc0 * c00 + wi * u00
        X01 = wc0 * c01 + wi * u01
        X10 = wc0 * c10 + wi * u10
        X11 = wc0 * c11 + wi * u11
        X20 = wc0 * c20 + wi * u20
        X21 = wc0 * c21 + wi * u21
        # K = Pxz S^-1, with the 2 x 2 inverse in closed form
        det = S00 * S11 - S01 * S01
        i00, i01, i11 = S11 / det, -S01 / det, S00 / det
        K00, K01 = X00 * i00 + X01 * i01, X00 * i01 + X01 * i11
        K10, K11 = X10 * i00 + X11 * i01, X10 * i01 + X11 * i11
        K20, K21 = X20 * i00 + X21 * i01, X20 * i01 + X21 * i11
        y0 = wrap_f(z0 - zp0)
        y1 = wrap_f(z1 - zp1)
        # x+ = x (+) K y
        n0 = x0 + (K00 * y0 + K01 * y1)
        if n0 < RHO_FLOOR_M:
            n0 = RHO_FLOOR_M
        n1 = wrap_f(x1 + (K10 * y0 + K11 * y1))
        n2 = wrap_f(x2 + (K20 * y0 + K21 * y1))
        # P+ = P - K S K^T  (K S K^T symmetric: 6 entries)
        A00, A01 = K00 * S00 + K01 * S01, K00 * S01 + K01 * S11
        A10, A11 = K10 * S00 + K11 * S01, K10 * S01 + K11 * S11
        A20, A21 = K20 * S00 + K21 * S01, K20 * S01 + K21 * S11
        m10 = A10 * K00 + A11 * K01
        m20 = A20 * K00 + A21 * K01
        m21 = A20 * K10 + A21 * K11
        P = self._Pt
        self._Pt = (P[0] - (A00 * K00 + A01 * K01), P[1] - m10, P[2] - m20,
                    P[3] - m10, P[4] - (A10 * K10 + A11 * K11), P[5] - m21,
                    P[6] - m20, P[7] - m21, P[8] - (A20 * K20 + A21 * K21))
        self._xt = (n0, n1, n2)
        self._y = (y0, y1)
        self._St = (S00, S01, S01, S11)
        self._x_arr = self._P_arr = self._y_arr = self._S_arr = None
