"""Pinhole camera: vectorised projection of world points with analytic pose Jacobians.

Frames: world (ENU, z up), vehicle (ISO 8855: x forward, y left, z up), camera (OpenCV: x right,
y down, z forward). Pixels: u right, v down, pixel centres at integer coordinates, so the image
covers ``[-0.5, W - 0.5] × [-0.5, H - 0.5]``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import cached_property

import gtsam
import numpy as np

from .se3 import as_matrix, as_pose3, inverse, pose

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
    _p_camera: np.ndarray | None = field(default=None, repr=False, compare=False)   # (N,3)
    _camera: "PinholeCamera | None" = field(default=None, repr=False, compare=False)

    def pullback(self, g: np.ndarray) -> np.ndarray:
        """(N,6) ``g[n] · d uv[n] / dξ``: per-point row vectors (N,2) (e.g. the gradient of a
        cost at ``uv``) pulled back to the pose, without forming the (N,2,6) Jacobian.

        With ``p_c = R_cv p_v + t_cv``, ``p_v' = Exp(−ξ)·p_v ≈ p_v + [p_v]× ω − v``: the row
        ``b = g · d uv / d p_c · R_cv`` (d/d p_v) gives ``d/dω = b × p_v`` and ``d/dv = −b``.
        Points at depth ≤ 0 get garbage; mask them (their ``g`` = 0 gives 0).
        """
        cam, p_c = self._camera, self._p_camera
        if cam is None or p_c is None:
            raise ValueError("this Projection was not made by PinholeCamera.project")
        g = np.asarray(g, dtype=float).reshape(-1, 2)
        K = cam.K
        z = p_c[:, 2]
        inv_z = 1.0 / np.where(z > 1e-9, z, 1.0)
        a = np.empty_like(p_c)
        a[:, 0] = g[:, 0] * K[0, 0] * inv_z
        a[:, 1] = (g[:, 0] * K[0, 1] + g[:, 1] * K[1, 1]) * inv_z
        a[:, 2] = -(a[:, 0] * p_c[:, 0] + a[:, 1] * p_c[:, 1]) * inv_z
        R_cv, t_cv = cam.camera_from_vehicle
        b = a @ R_cv                                   # (N,3) d/d p_v
        p_v = (p_c - t_cv) @ R_cv
        out = np.empty((len(p_c), 6))
        out[:, 0] = b[:, 1] * p_v[:, 2] - b[:, 2] * p_v[:, 1]
        out[:, 1] = b[:, 2] * p_v[:, 0] - b[:, 0] * p_v[:, 2]
        out[:, 2] = b[:, 0] * p_v[:, 1] - b[:, 1] * p_v[:, 0]
        out[:, 3:] = -b
        return out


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

    @cached_property
    def camera_from_vehicle(self) -> tuple[np.ndarray, np.ndarray]:
        """(R_camera_vehicle (3,3), t_camera_vehicle (3,)) of the extrinsic's inverse, read-only."""
        T_cv = inverse(self.T_vehicle_camera.matrix())
        R, t = T_cv[:3, :3].copy(), T_cv[:3, 3].copy()
        R.flags.writeable = t.flags.writeable = False
        return R, t

    def project_point(self, point_world: np.ndarray, T_world_vehicle, jacobian: bool = False
                      ) -> tuple[np.ndarray, float, np.ndarray | None]:
        """One point: pixel (2,), depth (m) and d(uv)/dξ (2,6) (or None) as :meth:`project`
        gives them, with the small-matrix arithmetic of a single point (a traffic light)."""
        # plain floats: for one point, numpy's per-operation overhead would dominate
        M = as_matrix(T_world_vehicle).tolist()
        (r00, r01, r02, r10, r11, r12, r20, r21, r22), (c0, c1, c2) = self._camera_from_vehicle_floats
        X, Y, Z = (float(v) for v in np.asarray(point_world, dtype=float).reshape(3))
        q = (X - M[0][3], Y - M[1][3], Z - M[2][3])
        v0 = M[0][0] * q[0] + M[1][0] * q[1] + M[2][0] * q[2]      # p_v = R_wvᵀ (X − t_wv)
        v1 = M[0][1] * q[0] + M[1][1] * q[1] + M[2][1] * q[2]
        v2 = M[0][2] * q[0] + M[1][2] * q[1] + M[2][2] * q[2]
        x = r00 * v0 + r01 * v1 + r02 * v2 + c0
        y = r10 * v0 + r11 * v1 + r12 * v2 + c1
        z = r20 * v0 + r21 * v1 + r22 * v2 + c2
        (fx, s, cx), (_, fy, cy) = self.K[0].tolist(), self.K[1].tolist()
        inv_z = 1.0 / z if z > 1e-9 else 1.0
        xn, yn = x * inv_z, y * inv_z
        uv = np.array([fx * xn + s * yn + cx, fy * yn + cy])
        if not jacobian:
            return uv, z, None
        rows = []
        for a0, a1, a2 in ((fx * inv_z, s * inv_z, -(fx * xn + s * yn) * inv_z),   # d u / d p_c
                           (0.0, fy * inv_z, -fy * yn * inv_z)):                   # d v / d p_c
            b0 = a0 * r00 + a1 * r10 + a2 * r20                                   # · R_cv: d / d p_v
            b1 = a0 * r01 + a1 * r11 + a2 * r21
            b2 = a0 * r02 + a1 * r12 + a2 * r22
            # p_v' ≈ p_v + [p_v]× ω − v (see Projection.pullback)
            rows.append((b1 * v2 - b2 * v1, b2 * v0 - b0 * v2, b0 * v1 - b1 * v0, -b0, -b1, -b2))
        return uv, z, np.array(rows)

    @cached_property
    def _camera_from_vehicle_floats(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        R, t = self.camera_from_vehicle
        return tuple(R.ravel().tolist()), tuple(t.tolist())

    def project(self, points_world: np.ndarray, T_world_vehicle, *, margin: float = 0.0,
                min_depth: float = 0.1, jacobian: bool = False) -> Projection:
        """Project world points for a vehicle pose.

        Args:
            points_world: (N,3) points in the world frame.
            T_world_vehicle: vehicle pose (Pose3 or 4×4).
            margin: pixels kept free at each image side for ``valid``.
            min_depth: points closer than this (m, along the optical axis) are not valid.
            jacobian: also return d(uv)/dξ (N,2,6), right perturbation of the vehicle pose
                (:meth:`Projection.pullback` gives a row vector times it without forming it).
        """
        X = np.asarray(points_world, dtype=float).reshape(-1, 3)
        M = as_matrix(T_world_vehicle)
        R_cv, t_cv = self.camera_from_vehicle
        R_cw = R_cv @ M[:3, :3].T                      # camera from world
        p_c = X @ R_cw.T + (t_cv - R_cw @ M[:3, 3])
        z = p_c[:, 2]
        inv_z = 1.0 / np.where(z > 1e-9, z, 1.0)
        xn = p_c[:, 0] * inv_z
        yn = p_c[:, 1] * inv_z
        K = self.K
        uv = np.empty((len(X), 2))
        uv[:, 0] = K[0, 0] * xn + K[0, 1] * yn + K[0, 2]
        uv[:, 1] = K[1, 1] * yn + K[1, 2]
        valid = (z > min_depth) & self.inside(uv, margin)
        proj = Projection(uv=uv, depth=z, valid=valid, _p_camera=p_c, _camera=self)
        if not jacobian:
            return proj
        J = np.stack([proj.pullback(np.broadcast_to([1.0, 0.0], uv.shape)),
                      proj.pullback(np.broadcast_to([0.0, 1.0], uv.shape))], axis=1)
        return dataclasses.replace(proj, jacobian=J)
