"""The pose graph's per-frame factors as compiled loops: the lane-border factor's residuals and
Jacobian over its points, and the wheel-odometry factor's.

The smoother re-linearises every factor of the window each frame (about ten lane-border and ten
odometry factors per frame at window 10); in numpy a lane-border evaluation is some hundred
array operations on ~300 points whose per-call overhead dominates (~0.3 ms), and an odometry
evaluation two dozen small GTSAM and numpy calls. :func:`lane_residuals` does the same
arithmetic point by point, compiled by numba: projection
(:meth:`~sparseloc.geometry.PinholeCamera.project`), Keys bicubic sampling of the padded cost
grid (:func:`~sparseloc.costmap.bicubic.sample_bicubic` through
:meth:`~sparseloc.costmap.CostMap.sample`, clamped at 0), the Cauchy whitening
(:func:`~sparseloc.backend.factors.cauchy_whiten`) and the pull-back of the cost gradient to the
pose (:meth:`~sparseloc.geometry.Projection.pullback`); :func:`wheel_odometry_residual` that of
:func:`~sparseloc.backend.factors.wheel_odometry_error`. Those functions stay the reference:
tests/test_backend_factors.py checks the pairs against each other and against finite
differences. Compiled once per machine (numba's cache; a few seconds the first time).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _keys(f: float):
    """Keys (a = −0.5) weights of the taps −1 … 2 at fraction f, and their derivatives."""
    f2 = f * f
    f3 = f2 * f
    w = (0.5 * (-f + 2.0 * f2 - f3), 0.5 * (2.0 - 5.0 * f2 + 3.0 * f3),
         0.5 * (f + 4.0 * f2 - 3.0 * f3), 0.5 * (f3 - f2))
    dw = (0.5 * (-1.0 + 4.0 * f - 3.0 * f2), 0.5 * (-10.0 * f + 9.0 * f2),
          0.5 * (1.0 + 8.0 * f - 9.0 * f2), 0.5 * (3.0 * f2 - 2.0 * f))
    return w, dw


@njit(cache=True, nogil=True)
def lane_residuals(points, T_world_vehicle, R_cv, t_cv, K, grid, pad, sx, sy, fill, cap, sigma, k,
                   weight, min_depth, jacobian, r_out, J_out):
    """Fill ``r_out`` (M,) with the whitened robust residuals of ``points`` (M,3) and, when
    ``jacobian``, ``J_out`` (M,6) with their Jacobian (right perturbation [ω, v]).

    ``T_world_vehicle`` (4,4); ``R_cv`` (3,3), ``t_cv`` (3,): camera from vehicle; ``K`` (3,3);
    ``grid`` (H,W) float32 padded cost, ``pad`` px, ``sx``, ``sy`` grid px per image px, ``fill``
    its value outside; ``cap`` the cost of points at depth ≤ ``min_depth``; ``sigma`` px per standard
    deviation, ``k`` the Cauchy scale in σ, ``weight`` on every residual.
    """
    h, w = grid.shape
    fx, skew, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    for n in range(points.shape[0]):
        # vehicle and camera frame
        q0 = points[n, 0] - T_world_vehicle[0, 3]
        q1 = points[n, 1] - T_world_vehicle[1, 3]
        q2 = points[n, 2] - T_world_vehicle[2, 3]
        pv0 = T_world_vehicle[0, 0] * q0 + T_world_vehicle[1, 0] * q1 + T_world_vehicle[2, 0] * q2
        pv1 = T_world_vehicle[0, 1] * q0 + T_world_vehicle[1, 1] * q1 + T_world_vehicle[2, 1] * q2
        pv2 = T_world_vehicle[0, 2] * q0 + T_world_vehicle[1, 2] * q1 + T_world_vehicle[2, 2] * q2
        pc0 = R_cv[0, 0] * pv0 + R_cv[0, 1] * pv1 + R_cv[0, 2] * pv2 + t_cv[0]
        pc1 = R_cv[1, 0] * pv0 + R_cv[1, 1] * pv1 + R_cv[1, 2] * pv2 + t_cv[1]
        z = R_cv[2, 0] * pv0 + R_cv[2, 1] * pv1 + R_cv[2, 2] * pv2 + t_cv[2]
        c = cap
        gu = 0.0
        gv = 0.0
        inv_z = 1.0
        if z > min_depth:
            inv_z = 1.0 / z
            xn = pc0 * inv_z
            yn = pc1 * inv_z
            x = (fx * xn + skew * yn + cx + 0.5) * sx - 0.5 + pad
            y = (fy * yn + cy + 0.5) * sy - 0.5 + pad
            c = fill
            if x >= 1.0 and x <= w - 3.0 and y >= 1.0 and y <= h - 3.0:
                ix = math.floor(x)
                iy = math.floor(y)
                wx, dwx = _keys(x - ix)
                wy, dwy = _keys(y - iy)
                i0 = int(ix) - 1
                j0 = int(iy) - 1
                val = 0.0
                dx = 0.0
                dy = 0.0
                for r in range(4):
                    row = 0.0
                    drow = 0.0
                    for cc in range(4):
                        p = float(grid[j0 + r, i0 + cc]) - fill
                        row += wx[cc] * p
                        drow += dwx[cc] * p
                    val += wy[r] * row
                    dx += wy[r] * drow
                    dy += dwy[r] * row
                c = fill + val
                if c < 0.0:
                    c = 0.0
                else:
                    gu = dx * sx
                    gv = dy * sy
        # Cauchy whitening of c / sigma (c >= 0)
        rr = c / sigma
        xk = (rr / k) ** 2
        L = math.log1p(xk)
        sq = math.sqrt(L)
        r_out[n] = weight * k * sq
        if not jacobian:
            continue
        d = 1.0 if xk < 1e-12 else rr / (k * sq * (1.0 + xk))
        s = weight / sigma * d
        gu *= s
        gv *= s
        # pull the gradient back to the pose: a = g · d uv / d p_c, b = a · R_cv (d / d p_v)
        a0 = gu * fx * inv_z
        a1 = (gu * skew + gv * fy) * inv_z
        a2 = -(a0 * pc0 + a1 * pc1) * inv_z
        b0 = a0 * R_cv[0, 0] + a1 * R_cv[1, 0] + a2 * R_cv[2, 0]
        b1 = a0 * R_cv[0, 1] + a1 * R_cv[1, 1] + a2 * R_cv[2, 1]
        b2 = a0 * R_cv[0, 2] + a1 * R_cv[1, 2] + a2 * R_cv[2, 2]
        J_out[n, 0] = b1 * pv2 - b2 * pv1
        J_out[n, 1] = b2 * pv0 - b0 * pv2
        J_out[n, 2] = b0 * pv1 - b1 * pv0
        J_out[n, 3] = -b0
        J_out[n, 4] = -b1
        J_out[n, 5] = -b2


def lane_border_residuals(T_world_vehicle: np.ndarray, points: np.ndarray, camera, costmap, cap: float,
                          sigma: float, k: float, jacobian: bool = False, min_depth: float = 1.0,
                          weight: float = 1.0):
    """:func:`~sparseloc.backend.factors.lane_border_error` on a :class:`~sparseloc.costmap.CostMap`
    through :func:`lane_residuals`: residuals (M,) and Jacobian (M,6) or None.

    ``T_world_vehicle`` (4,4) float64; ``points`` (M,3) C-contiguous float64.
    """
    R_cv, t_cv = camera.camera_from_vehicle
    sx, sy = costmap.scale_xy
    m = len(points)
    r = np.empty(m)
    J = np.empty((m, 6)) if jacobian else np.empty((0, 6))
    lane_residuals(points, T_world_vehicle, R_cv, t_cv, camera.K, costmap.grid, float(costmap.pad), sx, sy,
                   float(costmap.cap), float(cap), float(sigma), float(k), float(weight), float(min_depth),
                   jacobian, r, J)
    return r, (J if jacobian else None)


# --------------------------------------------------------------------------- wheel odometry


@njit(cache=True, nogil=True)
def _skew(w):
    S = np.zeros((3, 3))
    S[0, 1], S[0, 2], S[1, 2] = -w[2], w[1], -w[0]
    S[1, 0], S[2, 0], S[2, 1] = w[2], -w[1], w[0]
    return S


@njit(cache=True, nogil=True)
def _mm(A, B):
    """A (n,k) · B (k,m) by loops (BLAS calls cost more than the arithmetic at these sizes)."""
    n, k = A.shape
    m = B.shape[1]
    C = np.zeros((n, m))
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for q in range(k):
                acc += A[i, q] * B[q, j]
            C[i, j] = acc
    return C


@njit(cache=True, nogil=True)
def _mv(A, x):
    """A (n,k) · x (k,) by loops."""
    n, k = A.shape
    y = np.zeros(n)
    for i in range(n):
        acc = 0.0
        for q in range(k):
            acc += A[i, q] * x[q]
        y[i] = acc
    return y


@njit(cache=True, nogil=True)
def _half_cot_coefficient(theta):
    """(1 − (θ/2)·cot(θ/2)) / θ², which is also 1/θ² − (1 + cos θ) / (2θ sin θ): 1/12 at 0."""
    if theta < 1e-2:
        t2 = theta * theta
        return 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0
    return (1.0 - 0.5 * theta / math.tan(0.5 * theta)) / (theta * theta)


@njit(cache=True, nogil=True)
def wheel_odometry_residual(T_prev, T_next, R_meas, t_meas, scale, yaw_bias, dt, jacobian, e_out, H_out):
    """GTSAM's ``Log(M⁻¹ · T_prev⁻¹ · T_next)`` (6,) into ``e_out``, ``M = (R_meas·Rz(−b·dt),
    s·t_meas)``, and (when ``jacobian``) the Jacobians w.r.t. T_prev, T_next (right
    perturbations [ω, v]), s and b into ``H_out`` (6,14): columns 0–5, 6–11, 12, 13.
    Returns False, touching nothing, when the residual rotation is within ~2.6° of π (the
    caller then asks GTSAM)."""
    a = -yaw_bias * dt
    Rz = np.eye(3)
    Rz[0, 0], Rz[0, 1], Rz[1, 0], Rz[1, 1] = math.cos(a), -math.sin(a), math.sin(a), math.cos(a)
    R_M = _mm(R_meas, Rz)
    t_M = scale * t_meas
    R_p, R_n = T_prev[:3, :3], T_next[:3, :3]
    R_D = _mm(R_p.T, R_n)
    t_D = _mv(R_p.T, T_next[:3, 3] - T_prev[:3, 3])
    R_E = _mm(R_M.T, R_D)
    t_E = _mv(R_M.T, t_D - t_M)
    tr = R_E[0, 0] + R_E[1, 1] + R_E[2, 2]
    if tr + 1.0 < 1e-3:
        return False
    axis = np.array([R_E[2, 1] - R_E[1, 2], R_E[0, 2] - R_E[2, 0], R_E[1, 0] - R_E[0, 1]])
    sin2 = math.sqrt(axis[0] ** 2 + axis[1] ** 2 + axis[2] ** 2)   # 2 sin θ
    theta = math.atan2(0.5 * sin2, 0.5 * (tr - 1.0))
    w = axis * (0.5 if theta < 1e-8 else theta / sin2)
    W = _skew(w)
    g = _half_cot_coefficient(theta)
    Wt = _mv(W, t_E)
    u = t_E - 0.5 * Wt + g * _mv(W, Wt)
    e_out[:3] = w
    e_out[3:] = u
    if not jacobian:
        return True
    # GTSAM's Pose3::LogmapDerivative: [[Jw, 0], [−Jw Q Jw, Jw]]
    Jw = np.eye(3) + 0.5 * W + g * _mm(W, W)
    V = _skew(u)
    WV, VW = _mm(W, V), _mm(V, W)
    WVW = _mm(WV, W)
    if theta < 2e-2:   # series of the coefficients below (the closed forms cancel badly)
        t2 = theta * theta
        ca = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0
        cb = -1.0 / 24.0 + t2 / 720.0 - t2 * t2 / 40320.0
        cc = -1.0 / 120.0 + t2 / 5040.0 - t2 * t2 / 362880.0
    else:
        s_, c_ = math.sin(theta), math.cos(theta)
        t3 = theta ** 3
        ca = (theta - s_) / t3
        cb = (1.0 - 0.5 * theta * theta - c_) / (t3 * theta)
        cc = (theta - s_ - t3 / 6.0) / (t3 * theta * theta)
    Q = (-0.5 * V + ca * (WV + VW - WVW) + cb * (_mm(W, WV) + _mm(VW, W) - 3.0 * WVW)
         - 0.5 * (cb - 3.0 * cc) * (_mm(WVW, W) + _mm(W, WVW)))
    J = np.zeros((6, 6))
    J[:3, :3] = Jw
    J[3:, 3:] = Jw
    J[3:, :3] = -_mm(_mm(Jw, Q), Jw)
    # H_prev = −J · Ad(D⁻¹); Ad(T) = [[R, 0], [[t]× R, R]]
    Ri = R_D.T
    ti = -_mv(Ri, t_D)
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = Ri
    Ad[3:, 3:] = Ri
    Ad[3:, :3] = _mm(_skew(ti), Ri)
    H_out[:, 0:6] = -_mm(J, Ad)
    H_out[:, 6:12] = J
    # the scalars through Ad(E⁻¹) (see factors.wheel_odometry_error)
    Ri = R_E.T
    ti = -_mv(Ri, t_E)
    Ad[:3, :3] = Ri
    Ad[3:, 3:] = Ri
    Ad[3:, :3] = _mm(_skew(ti), Ri)
    Ad[:3, 3:] = 0.0
    A = _mm(J, Ad)
    RMt = _mv(R_M.T, t_meas)
    H_out[:, 12] = -_mv(A[:, 3:], RMt)
    H_out[:, 13] = dt * A[:, 2]
    return True
