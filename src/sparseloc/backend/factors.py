"""Factors of the pose graph (Petek et al. 2022, §5), each one small function filling its Jacobian.

* Lane borders: one factor per frame, one residual per visible map border point: the cost map
  at its projection, under a Cauchy kernel applied per point (a whitened residual
  ``r̃ = k·sqrt(log(1 + (c/σ)²/k²))``, so that ``½ r̃² = ρ(c/σ)``); its Jacobian is the cost-map
  gradient times the camera Jacobian, chained through the kernel. Points leaving the image cost
  the cap with zero gradient, and the cost map ramps to the cap at its borders, so there is no
  jump.
* Traffic lights: pixel error between an associated detection centre and the reprojected map
  light, whitened by the detection's predicted centre variance, under GTSAM's Cauchy kernel.
* Odometry: GTSAM's ``BetweenFactorPose3``, or with the wheel-odometry scale and yaw-rate bias
  estimated (:func:`wheel_odometry_factor`).
* Road surface (beyond the paper): the vehicle origin (rear axle, on the ground) lies on the road
  plane fitted to the nearby map borders, and the body is level with it up to its pitch and roll
  on the suspension.
"""

from __future__ import annotations

from typing import Callable

import gtsam
import numpy as np

from ..costmap import CostMap
from ..geometry import PinholeCamera, as_matrix
from .kernels import lane_border_residuals, wheel_odometry_residual


def cauchy_whiten(r: np.ndarray, k: float) -> tuple[np.ndarray, np.ndarray]:
    """Robust residual ``r̃ = k·sqrt(log(1 + r²/k²))`` (r ≥ 0 or signed) and dr̃/dr.

    ``½ r̃²`` is the Cauchy loss ``ρ(r) = (k²/2)·log(1 + r²/k²)``; dr̃/dr → 1 as r → 0.
    """
    r = np.asarray(r, dtype=float)
    x = (r / k) ** 2
    L = np.log1p(x)
    rt = np.sign(r) * k * np.sqrt(L)
    small = x < 1e-12
    safe_L = np.where(small, 1.0, L)
    d = np.where(small, 1.0, np.abs(r) / (k * np.sqrt(safe_L) * (1.0 + x)))
    return rt, d


def lane_border_error(T_world_vehicle: gtsam.Pose3, points: np.ndarray, camera: PinholeCamera,
                      sample: CostMap | Callable, cap: float, sigma: float, k: float,
                      jacobian: bool = False, min_depth: float = 1.0, weight: float = 1.0):
    """Whitened robust residuals (M,) of lane-border points and their Jacobian (M,6).

    Args:
        points: (M,3) map border points (world).
        sample: a :class:`~sparseloc.costmap.CostMap` (evaluated by the compiled loop of
            :mod:`~sparseloc.backend.kernels`, the same arithmetic), or any
            ``uv (M,2) -> (cost (M,), grad (M,2))`` (numpy, below).
        cap: cost of a point behind the camera (``min_depth``).
        sigma: cost (px) that counts as one standard deviation.
        k: Cauchy scale in units of sigma.
        weight: factor on every residual after the kernel (< 1 when the points are correlated
            and should count as fewer independent measurements).
    """
    if isinstance(sample, CostMap):
        return lane_border_residuals(as_matrix(T_world_vehicle), np.ascontiguousarray(points, dtype=float),
                                     camera, sample, cap, sigma, k, jacobian, min_depth, weight)
    proj = camera.project(points, T_world_vehicle, min_depth=min_depth)
    front = proj.depth > min_depth
    all_front = bool(front.all())
    c, g = sample(proj.uv if all_front else np.where(front[:, None], proj.uv, -1e6))
    if not all_front:
        c = np.where(front, c, cap)
    rt, d = cauchy_whiten(c / sigma, k)
    if not jacobian:
        return weight * rt, None
    if not all_front:
        g = np.where(front[:, None], g, 0.0)
    J = proj.pullback(g)
    J *= (weight / sigma * d)[:, None]
    return weight * rt, J


def lane_border_factor(key: int, points: np.ndarray, camera: PinholeCamera, sample: CostMap | Callable,
                       cap: float, sigma: float, k: float, weight: float = 1.0) -> gtsam.CustomFactor:
    """A ``CustomFactor`` on pose ``key`` with one residual per border point."""
    pts = np.ascontiguousarray(points, dtype=float)
    model = gtsam.noiseModel.Unit.Create(len(pts))

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        T = values.atPose3(this.keys()[0])
        r, J = lane_border_error(T, pts, camera, sample, cap, sigma, k, jacobian=jacobians is not None,
                                 weight=weight)
        if jacobians is not None:
            jacobians[0] = J
        return r

    return gtsam.CustomFactor(model, [key], error)


def light_error(T_world_vehicle: gtsam.Pose3, center_world: np.ndarray, detection_uv: np.ndarray,
                camera: PinholeCamera, jacobian: bool = False):
    """Pixel error (2,) reprojection − detection of one light centre, and its Jacobian (2,6)."""
    uv, depth, J = camera.project_point(center_world, T_world_vehicle, jacobian=jacobian)
    if depth <= 0.5:
        e = np.zeros(2)   # behind the camera: no information (never happens for matched lights)
        return e, (np.zeros((2, 6)) if jacobian else None)
    return uv - detection_uv, J


def light_factor(key: int, center_world: np.ndarray, detection_uv: np.ndarray, center_var: np.ndarray,
                 camera: PinholeCamera, k: float) -> gtsam.CustomFactor:
    """Traffic-light reprojection factor with information from the predicted centre variance."""
    c = np.asarray(center_world, dtype=float).copy()
    z = np.asarray(detection_uv, dtype=float).copy()
    sig = np.sqrt(np.maximum(np.asarray(center_var, dtype=float), 1e-4))
    model = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(k),
                                           gtsam.noiseModel.Diagonal.Sigmas(sig))

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        T = values.atPose3(this.keys()[0])
        e, J = light_error(T, c, z, camera, jacobian=jacobians is not None)
        if jacobians is not None:
            jacobians[0] = J
        return e

    return gtsam.CustomFactor(model, [key], error)


def ground_error(T_world_vehicle: gtsam.Pose3, normal: np.ndarray, offset: float, jacobian: bool = False):
    """Deviation (3,) of the vehicle from the road plane ``n·p + d = 0`` and its Jacobian (3,6)
    (right perturbations [ω, v]).

    Error ``[a_x, a_y, h]``: ``a = R⁻¹ n``, the plane normal in the vehicle frame, whose x and y
    components are the sines of the body's pitch and (minus) roll relative to the road, and
    ``h = n·t + d``, the height (m) of the vehicle origin above the plane.
    """
    # plain floats: numpy's per-operation overhead would dominate on 3-vectors
    M = as_matrix(T_world_vehicle).tolist()
    n0, n1, n2 = (float(v) for v in np.asarray(normal, dtype=float).reshape(3))
    a = [M[0][i] * n0 + M[1][i] * n1 + M[2][i] * n2 for i in range(3)]     # Rᵀ n
    e = np.array([a[0], a[1], n0 * M[0][3] + n1 * M[1][3] + n2 * M[2][3] + offset])
    if not jacobian:
        return e, None
    # R' = R Exp(ω): a' = a + a × ω (rows x, y of [a]×);  t' = t + R v: d h / d v = nᵀ R
    return e, np.array([[0.0, -a[2], a[1], 0.0, 0.0, 0.0],
                        [a[2], 0.0, -a[0], 0.0, 0.0, 0.0],
                        [0.0, 0.0, 0.0, a[0], a[1], a[2]]])


def ground_factor(key: int, normal: np.ndarray, offset: float, sigma: np.ndarray) -> gtsam.CustomFactor:
    """Road-surface factor on pose ``key``; ``sigma`` (3,) = [pitch rad, roll rad, height m]."""
    n = np.asarray(normal, dtype=float).copy()
    d = float(offset)
    model = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigma, dtype=float))

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        e, J = ground_error(values.atPose3(this.keys()[0]), n, d, jacobian=jacobians is not None)
        if jacobians is not None:
            jacobians[0] = J
        return e

    return gtsam.CustomFactor(model, [key], error)


def odometry_factor(key_from: int, key_to: int, delta: np.ndarray, sigma: np.ndarray) -> gtsam.BetweenFactorPose3:
    """``BetweenFactorPose3`` for a measured ``T_from_to`` with per-axis sigmas [ω, v] (6,)."""
    from ..geometry import as_pose3

    return gtsam.BetweenFactorPose3(key_from, key_to, as_pose3(delta),
                                    gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigma, dtype=float)))


def corrected_odometry(delta, scale: float = 1.0, yaw_bias: float = 0.0,
                       dt: float = 0.0) -> gtsam.Pose3:
    """The measured step (4,4, or a Pose3) rid of the wheel odometry's systematic errors:
    ``M = (R_meas · Rz(−b·dt), s · t_meas)``, scale s, yaw-rate bias b (rad/s) over ``dt`` s."""
    if not isinstance(delta, gtsam.Pose3):
        d = np.asarray(delta, dtype=float)
        delta = gtsam.Pose3(gtsam.Rot3(d[:3, :3]), d[:3, 3])
    R = delta.rotation()
    if yaw_bias * dt != 0.0:   # (Rz(0) is the identity: composing it changes nothing)
        R = R.compose(gtsam.Rot3.Rz(-yaw_bias * dt))
    return gtsam.Pose3(R, scale * delta.translation())


def wheel_odometry_error(T_prev: gtsam.Pose3, T_next: gtsam.Pose3, delta,
                         scale: float = 1.0, yaw_bias: float = 0.0, dt: float = 0.0,
                         jacobian: bool = False):
    """Error (6,) ``Log(M⁻¹ · T_prev⁻¹ · T_next)`` of an odometry step (4,4, or a Pose3)
    corrected for the two systematic errors of wheel odometry: the translation scaled by the
    scale s (tyre radius) and the rotation rid of a yaw-rate bias b (rad/s) over the step's
    ``dt`` s, ``M = (R_meas · Rz(−b·dt), s · t_meas)``. Jacobians w.r.t. T_prev (6,6), T_next
    (6,6) (right perturbations), s (6,1) and b (6,1).
    """
    if not isinstance(delta, gtsam.Pose3):
        d = np.asarray(delta, dtype=float)
        delta = gtsam.Pose3(gtsam.Rot3(d[:3, :3]), d[:3, 3])
    return _wheel_odometry_error(T_prev, T_next, delta, delta.rotation().unrotate(delta.translation()),
                                 scale, yaw_bias, dt, jacobian)


def _wheel_odometry_error(T_prev, T_next, delta: gtsam.Pose3, Rt_t: np.ndarray, scale: float,
                          yaw_bias: float, dt: float, jacobian: bool):
    """:func:`wheel_odometry_error` with ``Rt_t`` = R_measᵀ t_meas (3,) given (a factor keeps it)."""
    M = corrected_odometry(delta, scale, yaw_bias, dt)
    D = T_prev.between(T_next)
    E = M.between(D)
    e = gtsam.Pose3.Logmap(E)
    if not jacobian:
        return e, None
    J = gtsam.Pose3.LogmapDerivative(E)          # d Log(E · Exp(δ)) / dδ at δ = 0
    H_prev = -J @ D.inverse().AdjointMap()
    # M(s + δ) = M · Exp([0, R_Mᵀ t δ]) and M(b + δ) = M · Exp([0, 0, −dt δ, 0]); E = M⁻¹ D
    # then moves by Exp(−ξ) on the left, i.e. by −Ad(E⁻¹) ξ on the right
    Ad = J @ E.inverse().AdjointMap()
    # R_Mᵀ t = Rz(b·dt) R_measᵀ t
    RMt = Rt_t if yaw_bias * dt == 0.0 else gtsam.Rot3.Rz(yaw_bias * dt).rotate(Rt_t)
    H_s = -(Ad[:, 3:] @ RMt)[:, None]
    H_b = (dt * Ad[:, 2])[:, None]
    return e, (H_prev, J, H_s, H_b)


def wheel_odometry_factor(key_prev: int, key_next: int, delta: np.ndarray, sigma: np.ndarray, *,
                          key_scale: int | None = None, key_bias: int | None = None,
                          dt: float = 0.0) -> gtsam.CustomFactor:
    """Odometry between two poses with the wheel-odometry scale and/or yaw-rate bias as extra
    scalar variables (None: not estimated, s = 1 and b = 0)."""
    d = np.asarray(delta, dtype=float)
    d = gtsam.Pose3(gtsam.Rot3(d[:3, :3]), d[:3, 3])
    Rt_t = d.rotation().unrotate(d.translation())
    model = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigma, dtype=float))
    # the estimated scalars, each with the index of its Jacobian in wheel_odometry_error's
    extra = [(k, i) for k, i in ((key_scale, 2), (key_bias, 3)) if k is not None]
    keys = [key_prev, key_next] + [k for k, _ in extra]

    R_meas, t_meas = d.rotation().matrix(), np.asarray(d.translation(), dtype=float)
    e_buf, H_buf = np.empty(6), np.empty((6, 14))

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        s = values.atDouble(key_scale) if key_scale is not None else 1.0
        b = values.atDouble(key_bias) if key_bias is not None else 0.0
        A, B = values.atPose3(key_prev), values.atPose3(key_next)
        # the compiled arithmetic (kernels.wheel_odometry_residual); GTSAM's near a half turn
        if wheel_odometry_residual(A.matrix(), B.matrix(), R_meas, t_meas, s, b, dt, jacobians is not None,
                                   e_buf, H_buf):
            e = e_buf.copy()
            H = (H_buf[:, :6], H_buf[:, 6:12], H_buf[:, 12:13], H_buf[:, 13:14])
        else:
            e, H = _wheel_odometry_error(A, B, d, Rt_t, s, b, dt, jacobians is not None)
        if jacobians is not None:
            jacobians[0], jacobians[1] = H[0], H[1]
            for j, (_, i) in enumerate(extra, start=2):
                jacobians[j] = H[i]
        return e

    return gtsam.CustomFactor(model, keys, error)
