"""Geometry conventions of sparseloc: SE(3) helpers, pose errors, pinhole camera.

A single pose is a ``gtsam.Pose3`` named ``T_a_b``; a trajectory is an (N,4,4) numpy array.
"""

from .camera import PinholeCamera, Projection, forward_camera_extrinsic
from .se3 import (
    PoseError,
    as_matrix,
    as_pose3,
    error_statistics,
    inverse,
    matrices_from_xyz_ypr,
    orthonormalize,
    pose,
    pose_error,
    pose_matrix,
    quaternion_from_rotation,
    retract,
    rot_to_ypr,
    rotation_from_quaternion,
    skew,
    transform_points,
    ypr_to_rot,
)

__all__ = [
    "PinholeCamera", "Projection", "forward_camera_extrinsic", "PoseError", "as_matrix",
    "as_pose3", "error_statistics", "inverse", "matrices_from_xyz_ypr", "orthonormalize", "pose",
    "pose_error", "pose_matrix", "quaternion_from_rotation", "retract",
    "rotation_from_quaternion", "rot_to_ypr", "skew", "transform_points", "ypr_to_rot",
]
