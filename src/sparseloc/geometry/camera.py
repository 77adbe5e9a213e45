"""Pinhole camera: vectorised projection of world points with analytic pose Jacobians.

Frames: world (ENU, z up), vehicle (ISO 8855: x forward, y left, z up), camera (OpenCV: x right,
y down, z forward). Pixels: u right, v down, pixel centres at integer coordinates, so the image
covers ``[-0.5, W - 0.5] × [-0.5, H - 0.5]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from .se3 import as_matrix, as_pose3, inverse, pose, skew

# Rotation that maps vehicle-frame axes into camera-frame axes for a camera looking forward:
# camera x = -vehicle y, camera y = -vehicle z, camera z = vehicle x.
R_CAMERA_VEHICLE_FORWARD = np.array([[0.0, -1.0, 0.0],
                                     [0.0, 0.0, -1.0],
                                     [1.0, 0.0, 0.0]])


def forward_camera_extrinsic(x: float = 1.5, y: float = 0.0, z: float = 1.5,
                             pitch_down: float = 0.0, yaw: float = 0.0) -> gtsam.Pose3:
    """``T_vehicle_camera`` of a forward-looking camera at (x, y, z) in the vehicle frame.

    ``pitch_down`` (rad, positive = tilted toward the road) and ``yaw`` (rad, positive = left)
    rotate the optical axis away from the vehicle's x axis.
    """
    R_vehicle_camera = (pose(yaw=yaw, pitch=pitch_down).rotation().matrix()
                        @ R_CAMERA_VEHICLE_FORWARD.T)
    return gtsam.Pose3(gtsam.Rot3(R_vehicle_camera), np.array([x, y, z], dtype=float))


@dataclass(frozen=True)
class Projection:
    """Result of :meth:`PinholeCamera.project` for N points.

    Attributes:
        uv: (N,2) pixel coordinates (undefined where depth ≤ 0; finite everywhere).
        depth: (N,) z in the camera frame, metres.
        valid: (N,) bool: in front of the camera (depth > ``min_depth``) and inside the image
            shrunk by ``margin`` pixels on each side.
        jacobian: (N,2,6) d(uv)/dξ for the right perturbation ``T_world_vehicle · Exp(ξ)``,
            ξ = [ω, v] (GTSAM's convention), or None when not asked for.
    """

    uv: np.ndarray
    depth: np.ndarray
    valid: np.ndarray
    jacobian: np.ndarray | None = None


@dataclass(frozen=True)
class PinholeCamera:
    """An undistorted pinhole camera rigidly mounted on the vehicle.

    Attributes:
        K: (3,3) intrinsic matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]].
        width, height: image size in pixels.
        T_vehicle_camera: extrinsic, maps camera-frame points into the vehicle frame.
    """

    K: np.ndarray
    width: int
    height: int
    T_vehicle_camera: gtsam.Pose3 = field(default_factory=forward_camera_extrinsic)

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=float)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"camera intrinsics must be a finite 3x3 matrix with fx, fy > 0; got {K!r}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "T_vehicle_camera", as_pose3(self.T_vehicle_camera))

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float,
                 T_vehicle_camera: gtsam.Pose3 | None = None) -> "PinholeCamera":
        """Square-pixel camera with the principal point at the image centre."""
        f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2.0)
        K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
        return cls(K, width, height, T_vehicle_camera or forward_camera_extrinsic())

    def scaled(self, factor: float) -> "PinholeCamera":
        """The same camera for an image resized by ``factor`` (pixel-centre convention kept)."""
        S = np.diag([factor, factor, 1.0])
        K = S @ self.K
        K[0, 2] = (self.K[0, 2] + 0.5) * factor - 0.5
        K[1, 2] = (self.K[1, 2] + 0.5) * factor - 0.5
        return PinholeCamera(K, round(self.width * factor), round(self.height * factor),
                             self.T_vehicle_camera)

    def T_world_camera(self, T_world_vehicle) -> np.ndarray:
        """4×4 camera pose in the world for a vehicle pose."""
        return as_matrix(T_world_vehicle) @ self.T_vehicle_camera.matrix()

    def inside(self, uv: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N,) bool: pixel positions (N,2) inside the image shrunk by ``margin`` on each side."""
        lo = -0.5 + margin
        return ((uv[:, 0] >= lo) & (uv[:, 0] <= self.width - 0.5 - margin)
                & (uv[:, 1] >= lo) & (uv[:, 1] <= self.height - 0.5 - margin))

    def project(self, points_world: np.ndarray, T_world_vehicle, *, margin: float = 0.0,
                min_depth: float = 0.1, jacobian: bool = False) -> Projection:
        """Project world points for a vehicle pose.

        Args:
            points_world: (N,3) points in the world frame.
            T_world_vehicle: vehicle pose (Pose3 or 4×4).
            margin: pixels kept free at each image side for ``valid``.
            min_depth: points closer than this (m, along the optical axis) are not valid.
            jacobian: also return d(uv)/dξ (N,2,6), right perturbation of the vehicle pose.
        """
        X = np.asarray(points_world, dtype=float).reshape(-1, 3)
        T_vehicle_world = inverse(as_matrix(T_world_vehicle))
        p_v = X @ T_vehicle_world[:3, :3].T + T_vehicle_world[:3, 3]
        T_cv = inverse(self.T_vehicle_camera.matrix())
        R_cv = T_cv[:3, :3]
        p_c = p_v @ R_cv.T + T_cv[:3, 3]
        z = p_c[:, 2]
        safe_z = np.where(z > 1e-9, z, 1.0)
        xn = p_c[:, 0] / safe_z
        yn = p_c[:, 1] / safe_z
        K = self.K
        uv = np.stack([K[0, 0] * xn + K[0, 1] * yn + K[0, 2], K[1, 1] * yn + K[1, 2]], axis=1)
        valid = (z > min_depth) & self.inside(uv, margin)
        J = None
        if jacobian:
            # d(uv)/d(p_c): perspective division then intrinsics.
            inv_z = 1.0 / safe_z
            d_n = np.zeros((len(X), 2, 3))
            d_n[:, 0, 0] = inv_z
            d_n[:, 0, 2] = -xn * inv_z
            d_n[:, 1, 1] = inv_z
            d_n[:, 1, 2] = -yn * inv_z
            d_uv_dpc = np.einsum("ij,njk->nik", K[:2, :2], d_n)
            # d(p_v)/dξ for T_wv·Exp(ξ): p_v' = Exp(-ξ)·p_v ≈ p_v + [p_v]× ω − v.
            d_pv = np.concatenate([skew(p_v), np.broadcast_to(-np.eye(3), (len(X), 3, 3))], axis=2)
            d_pc = np.einsum("ij,njk->nik", R_cv, d_pv)
            J = np.einsum("nij,njk->nik", d_uv_dpc, d_pc)
        return Projection(uv=uv, depth=z, valid=valid, jacobian=J)
