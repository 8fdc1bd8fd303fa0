"""Observability of the leader from landmark bearings (Eq. 3-27 of Han et al. 2017), and an online index.

Model (Eq. 3): s' = f_v v + f_w w, f_v = [cos th, sin th, 0]^T, f_w = [0, 0, 1]^T; output per landmark
h = wrap(atan2(l_y - y, l_x - x) - th) (Eq. 11). With dx = l_x - x, dy = l_y - y, r = |(dx, dy)|:

    grad h = [dy / r^2, -dx / r^2, -1],     grad r = [-dx / r, -dy / r, 0],
    f_v . grad h = sin(h) / r,   f_v . grad r = -cos(h),   f_w . grad h = -1,   f_w . grad r = 0,

so every Lie derivative is a function g(h, r) and grad g = g_h grad h + g_r grad r. Exactly:

    L_fv h = sin h / r,  L_fw h = -1 (grad 0),  L_fv L_fv h = sin 2h / r^2,  L_fw L_fv h = -cos h / r.

(The paper's Eq. 12-17 take gradients of R^2-scaled functions, and its L_fw h = -R^2 is not a Lie
derivative; the ranks below come from the exact derivatives.)

Observability matrix (Eq. 8) per landmark, rows weighted by the input that excites them (a row with a
f_v's and b f_w's gets v^a w^b, so a standing robot contributes only grad h):

    order 1: grad h, v grad L_fv h, w grad L_fw h
    order 2: + v^2 grad L_fv L_fv h, v w grad L_fw L_fv h   (L_fv L_fw h, L_fw L_fw h are constant)

Results (tests/unit/test_observability.py): no landmark, rank 0; one landmark, rank 2 whatever the
motion (Lemma 1: every row is a combination of grad h and grad r, both orthogonal to the rotation about
the landmark, [-(y - l_y), x - l_x, 1]); two landmarks, rank 3 while moving (Lemma 2), rank 2 when
standing; robot collinear with both landmarks and driving along that line (w = 0), rank 2.

Online index (``windowed_observability_sv``): the smallest singular value of the linearised
observability matrix over a window of W steps along an (estimated) trajectory,
O = [H_0; H_1 Phi_1; ...; H_{W-1} Phi_{W-1}], Phi_j = F_{j-1} ... F_0. Each F is a shear
I + e_j (entries only in column 2), so Phi_j = I + sum_{i<j} e_i: O is built with one cumsum.

CLI: ``python -m agents.observability --landmarks K [--json]``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

__all__ = [
    "lie_observability_matrix",
    "observability_rank",
    "windowed_observability_matrix",
    "windowed_observability_sv",
    "generic_landmarks",
    "main",
]


def _as(name: str, a, ndim_shape: tuple[int | None, ...]) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.size == 0 and len(ndim_shape) == 2 and ndim_shape[1] is not None:
        arr = arr.reshape(0, ndim_shape[1])
    if arr.ndim != len(ndim_shape) or any(s is not None and s != d for s, d in zip(ndim_shape, arr.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in ndim_shape) + ("," if len(ndim_shape) == 1 else "") + ")"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    return arr


def lie_observability_matrix(
    pose: FloatArray, landmarks_xy: FloatArray, *, v: float = 1.0, w: float = 1.0, order: int = 2
) -> FloatArray:
    """Observability matrix (Eq. 8) at pose (3,) for landmarks (K, 2): shape (K * rows(order), 3).

    rows(0) = 1, rows(1) = 3, rows(2) = 5 (see module docstring); v, w weight the rows they excite.
    """
    s = _as("pose", pose, (3,))
    lm = _as("landmarks_xy", landmarks_xy, (None, 2))
    if order not in (0, 1, 2):
        raise ValueError(f"order must be 0, 1 or 2, got {order}")
    rows = []
    for lx, ly in lm:
        dx, dy = lx - s[0], ly - s[1]
        r2 = dx * dx + dy * dy
        r = math.sqrt(r2)
        h = math.atan2(dy, dx) - s[2]
        gh = np.array([dy / r2, -dx / r2, -1.0])
        gr = np.array([-dx / r, -dy / r, 0.0])
        sh, ch = math.sin(h), math.cos(h)
        rows.append(gh)
        if order >= 1:
            rows.append(v * (ch / r * gh - sh / r2 * gr))  # grad L_fv h
            rows.append(w * np.zeros(3))  # grad L_fw h = grad(-1)
        if order >= 2:
            s2, c2 = math.sin(2 * h), math.cos(2 * h)
            rows.append(v * v * (2 * c2 / r2 * gh - 2 * s2 / (r2 * r) * gr))  # grad L_fv L_fv h
            rows.append(v * w * (sh / r * gh + ch / r2 * gr))  # grad L_fw L_fv h
    return np.array(rows, dtype=np.float64).reshape(-1, 3)


def observability_rank(M: FloatArray, rtol: float = 1e-8) -> tuple[int, float]:
    """(rank, smallest of the 3 singular values) of an (m, 3) matrix; rank counts s > rtol * max(1, s_max)."""
    M = _as("M", M, (None, 3))
    if M.shape[0] == 0:
        return 0, 0.0
    sv = np.linalg.svd(M, compute_uv=False)
    sv3 = np.zeros(3)
    sv3[: sv.size] = sv[:3]
    tol = rtol * max(1.0, float(sv3[0]))
    return int(np.sum(sv3 > tol)), float(sv3[2])


def windowed_observability_matrix(
    poses: FloatArray, inputs: FloatArray, dt_s: float, landmarks_xy: FloatArray, valid=None
) -> FloatArray:
    """Linearised observability matrix O (W * K, 3) over a window: poses (W, 3), inputs (W, 2)
    (input j drives pose j -> j + 1), valid (W, K) bool (rows of unseen bearings are zero)."""
    p = _as("poses", poses, (None, 3))
    wn = p.shape[0]
    u = _as("inputs", inputs, (wn, 2))
    lm = _as("landmarks_xy", landmarks_xy, (None, 2))
    k = lm.shape[0]
    if k == 0 or wn == 0:
        return np.zeros((0, 3))
    # The same operations, in the same order, as the plain expressions (chord, mid, cumulative sums
    # a, b; hx = dy / r^2, hy = -dx / r^2, hx a + hy b - 1: bit for bit, the reference kept in
    # tests/unit/test_leader_hot_path.py), written into preallocated arrays with fewer temporaries
    # (this runs every 0.1 s in the leader's step).
    u0, u1 = u[:, 0], u[:, 1]
    dth = u1 * dt_s
    small = np.abs(dth) < 1e-9
    half = dth / 2.0
    if not small.any():
        chord = 2.0 * u0 / u1 * np.sin(half)
    elif small.all():
        chord = u0 * dt_s
    else:
        chord = np.where(small, u0 * dt_s, 2.0 * u0 / np.where(small, 1.0, u1) * np.sin(half))
    mid = p[:, 2] + half
    # Phi_j[0:2, 2] = sum_{i<j} (-chord_i sin mid_i, chord_i cos mid_i): one cumsum over both rows
    e = np.empty((2, wn))
    np.sin(mid, out=e[0])
    np.cos(mid, out=e[1])
    e[0] *= -chord
    e[1] *= chord
    ab = np.zeros((2, wn))
    np.cumsum(e[:, :-1], axis=1, out=ab[:, 1:])
    dx = lm[None, :, 0] - p[:, 0:1]
    dy = lm[None, :, 1] - p[:, 1:2]
    r2 = dx * dx + dy * dy
    O = np.empty((wn, k, 3))
    hx, hy, hz = O[:, :, 0], O[:, :, 1], O[:, :, 2]
    np.divide(dy, r2, out=hx)
    np.negative(dx, out=dx)
    np.divide(dx, r2, out=hy)
    np.multiply(hx, ab[0][:, None], out=hz)  # (H Phi)[:, 2] = hx a + hy b - 1
    np.multiply(hy, ab[1][:, None], out=dy)
    hz += dy
    hz -= 1.0
    if valid is not None:
        m = np.asarray(valid, dtype=bool)
        if m.shape != (wn, k):
            raise ValueError(f"valid must have shape ({wn}, {k}), got {m.shape}")
        O *= m[:, :, None]
    return O.reshape(-1, 3)


def windowed_observability_sv(
    poses: FloatArray, inputs: FloatArray, dt_s: float, landmarks_xy: FloatArray, valid=None
) -> float:
    """Smallest singular value (rad/m-scaled, unitless mix) of the windowed observability matrix.

    0 with no landmark or an unobservable window; grows with motion across the bearings. Pure.
    """
    O = windowed_observability_matrix(poses, inputs, dt_s, landmarks_xy, valid)
    if O.shape[0] < 3:
        return 0.0
    return float(np.linalg.svd(O, compute_uv=False)[2])


def generic_landmarks(k: int) -> FloatArray:
    """K landmark positions for the CLI: the scenario's (5, 5), (10, -5), then spread on a circle."""
    base = [(5.0, 5.0), (10.0, -5.0), (-4.0, 7.0), (3.0, -9.0)]
    out = base[:k]
    for i in range(len(out), k):
        ang = 0.7 + 2.0 * math.pi * i / max(k, 1) * 1.13
        out.append((8.0 * math.cos(ang), 8.0 * math.sin(ang)))
    return np.array(out, dtype=np.float64).reshape(-1, 2)


GENERIC_POSE = (0.3, -0.2, 0.4)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m agents.observability",
                                 description="Rank of the leader's Lie-derivative observability matrix (Eq. 8).")
    ap.add_argument("--landmarks", type=int, required=True, help="number of landmarks K >= 0")
    ap.add_argument("--v", type=float, default=0.4, help="forward speed weighting the f_v rows (m/s)")
    ap.add_argument("--w", type=float, default=0.2, help="turn rate weighting the f_w rows (rad/s)")
    ap.add_argument("--order", type=int, default=2, choices=(0, 1, 2))
    ap.add_argument("--json", action="store_true", help='print {"landmarks", "rank", "min_singular_value"}')
    a = ap.parse_args(argv)
    if a.landmarks < 0:
        ap.error("--landmarks must be >= 0")
    M = lie_observability_matrix(np.array(GENERIC_POSE), generic_landmarks(a.landmarks), v=a.v, w=a.w, order=a.order)
    rank, smin = observability_rank(M)
    if a.json:
        print(json.dumps({"landmarks": a.landmarks, "rank": rank, "min_singular_value": smin}))
    else:
        sv = np.linalg.svd(M, compute_uv=False) if M.size else np.zeros(0)
        print(f"landmarks: {a.landmarks}  pose: {GENERIC_POSE}  v={a.v} m/s  w={a.w} rad/s  order={a.order}")
        print(f"observability matrix: {M.shape[0]} x 3, rank {rank} of 3"
              f" ({'locally weakly observable' if rank == 3 else 'not observable'})")
        print("singular values: " + ", ".join(f"{s:.3e}" for s in sv[:3]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
