"""SE(3) conventions of the whole project, written once.

One choice everywhere:

* a single pose is a ``gtsam.Pose3`` named ``T_a_b`` (it maps points from frame b to frame a);
* a trajectory (many poses) is an ``(N, 4, 4)`` float64 numpy array of homogeneous matrices.

Rotation angles are intrinsic Z-Y-X (yaw about z, then pitch about the new y, then roll about the
new x), so ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``; this is what ``gtsam.Rot3.Ypr`` builds.
Radians inside; degrees only in reports (:class:`PoseError` carries both via ``as_report``).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

PoseLike = "gtsam.Pose3 | np.ndarray"


def pose(x: float = 0.0, y: float = 0.0, z: float = 0.0,
         yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0) -> gtsam.Pose3:
    """Pose from a translation (m) and intrinsic ZYX angles (rad)."""
    return gtsam.Pose3(gtsam.Rot3.Ypr(yaw, pitch, roll), np.array([x, y, z], dtype=float))


def as_matrix(T) -> np.ndarray:
    """4×4 (or N×4×4) float64 matrix of a ``gtsam.Pose3`` or of an array that already is one."""
    if isinstance(T, gtsam.Pose3):
        return T.matrix()
    M = np.asarray(T, dtype=float)
    if M.shape[-2:] != (4, 4):
        raise ValueError(f"expected a 4x4 pose matrix, got shape {M.shape}")
    return M


def as_pose3(T) -> gtsam.Pose3:
    """``gtsam.Pose3`` from a 4×4 matrix (orthonormalised) or a Pose3 (returned as is)."""
    if isinstance(T, gtsam.Pose3):
        return T
    M = as_matrix(T)
    if M.ndim != 2:
        raise ValueError(f"expected a single 4x4 pose, got shape {M.shape}")
    return gtsam.Pose3(gtsam.Rot3(orthonormalize(M[:3, :3])), M[:3, 3].copy())


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Closest rotation matrix (SVD projection) of a 3×3 or (N,3,3) array."""
    U, _, Vt = np.linalg.svd(R)
    D = np.ones(R.shape[:-1])
    D[..., -1] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


def inverse(M: np.ndarray) -> np.ndarray:
    """Inverse of a 4×4 or (N,4,4) rigid transform, without a general matrix inverse."""
    M = as_matrix(M)
    R = M[..., :3, :3]
    t = M[..., :3, 3]
    out = np.zeros_like(M)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(T, points: np.ndarray) -> np.ndarray:
    """Apply ``T_a_b`` to points (N,3) given in frame b; returns (N,3) in frame a."""
    M = as_matrix(T)
    P = np.asarray(points, dtype=float)
    return P @ M[:3, :3].T + M[:3, 3]


def rot_to_ypr(R: np.ndarray) -> np.ndarray:
    """Intrinsic ZYX angles (yaw, pitch, roll) in rad of a 3×3 or (N,3,3) rotation; shape (...,3).

    Inverse of ``R = Rz(yaw) Ry(pitch) Rx(roll)`` with pitch in [-π/2, π/2].
    """
    R = np.asarray(R, dtype=float)
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    return np.stack([yaw, pitch, roll], axis=-1)


def ypr_to_rot(ypr: np.ndarray) -> np.ndarray:
    """Rotation matrices (...,3,3) from intrinsic ZYX angles (...,3) in rad."""
    ypr = np.asarray(ypr, dtype=float)
    y, p, r = ypr[..., 0], ypr[..., 1], ypr[..., 2]
    cy, sy, cp, sp, cr, sr = np.cos(y), np.sin(y), np.cos(p), np.sin(p), np.cos(r), np.sin(r)
    R = np.empty(ypr.shape[:-1] + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def matrices_from_xyz_ypr(xyz: np.ndarray, ypr: np.ndarray) -> np.ndarray:
    """(N,4,4) poses from translations (N,3) and ZYX angles (N,3) in rad."""
    xyz = np.asarray(xyz, dtype=float)
    M = np.zeros(xyz.shape[:-1] + (4, 4))
    M[..., :3, :3] = ypr_to_rot(ypr)
    M[..., :3, 3] = xyz
    M[..., 3, 3] = 1.0
    return M


def skew(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices (...,3,3) with ``skew(w) @ x == cross(w, x)``."""
    w = np.asarray(w, dtype=float)
    S = np.zeros(w.shape[:-1] + (3, 3))
    S[..., 0, 1] = -w[..., 2]
    S[..., 0, 2] = w[..., 1]
    S[..., 1, 0] = w[..., 2]
    S[..., 1, 2] = -w[..., 0]
    S[..., 2, 0] = -w[..., 1]
    S[..., 2, 1] = w[..., 0]
    return S


def retract(T: gtsam.Pose3, xi: np.ndarray) -> gtsam.Pose3:
    """GTSAM's right perturbation ``T · Exp(ξ)`` with ξ = [ω (3), v (3)]."""
    return T.compose(gtsam.Pose3.Expmap(np.asarray(xi, dtype=float)))


def quaternion_from_rotation(R: np.ndarray) -> np.ndarray:
    """Unit quaternions [w, x, y, z] with w ≥ 0 of rotation matrices (3,3) or (N,3,3).

    Returns:
        (4,) or (N,4) float64.
    """
    R = np.asarray(R, dtype=float)
    q_xyzw = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    q = np.concatenate([q_xyzw[:, 3:], q_xyzw[:, :3]], axis=1)
    q[q[:, 0] < 0] *= -1.0
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q[0] if R.ndim == 2 else q


def rotation_from_quaternion(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrices (3,3) or (N,3,3) of quaternions [w, x, y, z] (4,) or (N,4).

    The quaternions are normalised first; they must be finite and non-zero.
    """
    q = np.asarray(q_wxyz, dtype=float)
    Q = q.reshape(-1, 4)
    Q = Q / np.linalg.norm(Q, axis=1, keepdims=True)
    R = Rotation.from_quat(np.concatenate([Q[:, 1:], Q[:, :1]], axis=1)).as_matrix()
    return R[0] if q.ndim == 1 else R


def pose_matrix(translation: np.ndarray, q_wxyz: np.ndarray) -> np.ndarray:
    """4×4 (or (N,4,4)) rigid transforms from translations (…,3) and quaternions [w,x,y,z] (…,4)."""
    t = np.asarray(translation, dtype=float)
    R = rotation_from_quaternion(q_wxyz)
    M = np.zeros(t.shape[:-1] + (4, 4))
    M[..., :3, :3] = R
    M[..., :3, 3] = t
    M[..., 3, 3] = 1.0
    return M


@dataclass(frozen=True)
class PoseError:
    """Error of estimates against ground truth, ``T_err = T_gt⁻¹ · T_est``.

    Expressed in the ground-truth vehicle frame (ISO 8855): lon = x, lat = y, z = z (m);
    yaw/pitch/roll = intrinsic ZYX angles of the error rotation (rad). Each field is a float for
    one pose or an (N,) array for a trajectory.
    """

    lon: np.ndarray
    lat: np.ndarray
    z: np.ndarray
    yaw: np.ndarray
    pitch: np.ndarray
    roll: np.ndarray

    FIELDS = ("lon", "lat", "z", "yaw", "pitch", "roll")

    def as_array(self, degrees: bool = True) -> np.ndarray:
        """(…,6) array lon, lat, z [m], yaw, pitch, roll [deg if ``degrees`` else rad]."""
        lin = np.stack([self.lon, self.lat, self.z], axis=-1)
        ang = np.stack([self.yaw, self.pitch, self.roll], axis=-1)
        return np.concatenate([lin, np.degrees(ang) if degrees else ang], axis=-1)


def pose_error(T_gt, T_est) -> PoseError:
    """Decompose ``T_gt⁻¹ · T_est`` into lon/lat/z/yaw/pitch/roll (see :class:`PoseError`).

    Args:
        T_gt: ground-truth ``T_world_vehicle``, a Pose3 or (4,4) / (N,4,4) array.
        T_est: estimate, same shape as ``T_gt``.
    """
    G = as_matrix(T_gt)
    E = as_matrix(T_est)
    if G.shape != E.shape:
        raise ValueError(f"ground truth {G.shape} and estimate {E.shape} differ in shape")
    D = inverse(G) @ E
    t = D[..., :3, 3]
    ypr = rot_to_ypr(D[..., :3, :3])
    return PoseError(lon=t[..., 0], lat=t[..., 1], z=t[..., 2],
                     yaw=ypr[..., 0], pitch=ypr[..., 1], roll=ypr[..., 2])


def error_statistics(err: PoseError) -> dict[str, dict[str, float]]:
    """RMSE and MAE of each component, metres and degrees: ``{"rmse": {...}, "mae": {...}}``."""
    A = np.atleast_2d(err.as_array(degrees=True))
    rmse = np.sqrt(np.mean(A**2, axis=0))
    mae = np.mean(np.abs(A), axis=0)
    return {
        "rmse": {k: float(v) for k, v in zip(PoseError.FIELDS, rmse)},
        "mae": {k: float(v) for k, v in zip(PoseError.FIELDS, mae)},
    }
