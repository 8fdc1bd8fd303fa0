"""EKF and EIF (extended information filter) for the leader pose from landmark bearings.

Same model as the particle filter (agents/estimation/leader_model.py):
x_{k+1} = f(x_k, u_k) + q_k, q_k ~ N(0, Q); z_k = h(x_k) + r_k, r_k ~ N(0, R = sigma_b^2 I).

EKF (covariance form), with F = df/dx at the estimate and H = dh/dx at the prediction:

    predict:  x <- f(x, u),  P <- F P F^T + Q
    update:   nu = wrap(z - h(x)),  S = H P H^T + R,  K = P H^T S^-1,
              x <- x + K nu (theta wrapped),  P <- (I - K H) P (I - K H)^T + K R K^T  (Joseph)

EIF (information form: Y = P^-1, y = Y x; Thrun, Burgard, Fox, Probabilistic Robotics, Table 3.6):

    predict:  x <- f(Y^-1 y, u),  Y <- (F Y^-1 F^T + Q)^-1,  y <- Y x
    update:   Y <- Y + H^T R^-1 H,  y <- y + H^T R^-1 (nu + H x),  x = Y^-1 y

The two are the same filter written two ways: the EIF equals the EKF to round-off (about 1e-12;
tests/unit/test_ekf_eif.py holds them to 1e-9). The paper's large EIF errors in Table 2 (gamma and
theta max about 0.5) therefore most likely come from its EIF's tuning/initialisation, not the method.
Only valid bearings (mask) enter an update; none valid = no update.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from agents.estimation.leader_model import (
    bearing_jacobian,
    bearings,
    check_shape,
    motion_jacobian,
    step,
)
from protocol.angles import wrap
from protocol.scenario import PFParams

FloatArray = NDArray[np.float64]

__all__ = ["BearingEKF", "BearingEIF"]


class _Base:
    def __init__(
        self,
        landmarks_xy: FloatArray,
        x0: FloatArray,
        P0: FloatArray,
        process_std: FloatArray,
        bearing_std_rad: float,
    ) -> None:
        lm = np.asarray(landmarks_xy, dtype=np.float64)
        self.landmarks_xy = check_shape("landmarks_xy", lm.reshape(0, 2) if lm.size == 0 else lm, (None, 2))
        self.k = self.landmarks_xy.shape[0]
        self.Q = np.diag(check_shape("process_std", process_std, (3,)) ** 2)
        self.r_var = float(bearing_std_rad) ** 2
        self._x0 = check_shape("x0", x0, (3,)).copy()
        self._P0 = check_shape("P0", P0, (3, 3)).copy()

    @classmethod
    def from_pf_params(cls, params: PFParams, landmarks_xy: FloatArray):
        """Same prior, process and measurement noise as a PF with these parameters."""
        return cls(
            landmarks_xy,
            np.asarray(params.init_mean, dtype=np.float64),
            np.diag(np.asarray(params.init_std, dtype=np.float64) ** 2),
            np.asarray(params.process_std, dtype=np.float64),
            params.bearing_std_rad,
        )

    def _masked(self, z_rad: FloatArray, valid) -> tuple[FloatArray, FloatArray]:
        z = np.asarray(z_rad, dtype=np.float64)
        if z.shape != (self.k,):
            raise ValueError(f"z_rad must have shape ({self.k},), got {z.shape}")
        if valid is None:
            mask = np.ones(self.k, dtype=bool)
        else:
            mask = np.asarray(valid, dtype=bool)
            if mask.shape != (self.k,):
                raise ValueError(f"valid must have shape ({self.k},), got {mask.shape}")
        return z[mask], self.landmarks_xy[mask]

    @staticmethod
    def _check_u(v: float, w: float, dt_s: float) -> None:
        if not (math.isfinite(v) and math.isfinite(w) and dt_s > 0):
            raise ValueError(f"predict needs finite v, w and dt_s > 0, got v={v}, w={w}, dt_s={dt_s}")


class BearingEKF(_Base):
    """Extended Kalman filter, covariance form. x (3,) [m, m, rad], P (3, 3)."""

    def __init__(self, landmarks_xy, x0, P0, process_std, bearing_std_rad) -> None:
        super().__init__(landmarks_xy, x0, P0, process_std, bearing_std_rad)
        self.x = self._x0.copy()
        self.x[2] = wrap(self.x[2])
        self.P = self._P0.copy()

    def predict(self, v: float, w: float, dt_s: float) -> None:
        self._check_u(v, w, dt_s)
        F = motion_jacobian(self.x, v, w, dt_s)
        self.x = step(self.x, v, w, dt_s)
        self.P = F @ self.P @ F.T + self.Q

    def update(self, z_rad: FloatArray, valid=None) -> None:
        z, lm = self._masked(z_rad, valid)
        if z.size == 0:
            return
        H = bearing_jacobian(self.x, lm)
        nu = wrap(z - bearings(self.x, lm))
        S = H @ self.P @ H.T + self.r_var * np.eye(z.size)
        K = np.linalg.solve(S, H @ self.P).T
        self.x = self.x + K @ nu
        self.x[2] = wrap(self.x[2])
        IKH = np.eye(3) - K @ H
        self.P = IKH @ self.P @ IKH.T + self.r_var * (K @ K.T)

    def estimate(self) -> tuple[FloatArray, FloatArray]:
        return self.x.copy(), self.P.copy()


class BearingEIF(_Base):
    """Extended information filter. Holds Y = P^-1 (3, 3) and y = Y x (3,)."""

    def __init__(self, landmarks_xy, x0, P0, process_std, bearing_std_rad) -> None:
        super().__init__(landmarks_xy, x0, P0, process_std, bearing_std_rad)
        x = self._x0.copy()
        x[2] = wrap(x[2])
        self.Y = np.linalg.inv(self._P0)
        self.y = self.Y @ x
        self._x = x

    def predict(self, v: float, w: float, dt_s: float) -> None:
        self._check_u(v, w, dt_s)
        x = self._x
        F = motion_jacobian(x, v, w, dt_s)
        xp = step(x, v, w, dt_s)
        self.Y = np.linalg.inv(F @ np.linalg.inv(self.Y) @ F.T + self.Q)
        self.y = self.Y @ xp
        self._x = xp

    def update(self, z_rad: FloatArray, valid=None) -> None:
        z, lm = self._masked(z_rad, valid)
        if z.size == 0:
            return
        xp = self._x
        H = bearing_jacobian(xp, lm)
        nu = wrap(z - bearings(xp, lm))
        HtRi = H.T / self.r_var
        self.Y = self.Y + HtRi @ H
        self.y = self.y + HtRi @ (nu + H @ xp)
        x = np.linalg.solve(self.Y, self.y)
        if x[2] != wrap(x[2]):
            x[2] = wrap(x[2])
            self.y = self.Y @ x
        self._x = x

    def estimate(self) -> tuple[FloatArray, FloatArray]:
        return self._x.copy(), np.linalg.inv(self.Y)
