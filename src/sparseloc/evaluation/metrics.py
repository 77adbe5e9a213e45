"""Pose-error metrics: lon/lat/z/yaw/pitch/roll of T_gt⁻¹ · T_est in the ground-truth vehicle frame (README, Conventions)."""

from __future__ import annotations

import numpy as np

from ..geometry import PoseError, error_statistics, pose_error


def trajectory_metrics(T_gt: np.ndarray, T_est: np.ndarray) -> dict:
    """RMSE and MAE (m, deg) of each component, frames, and the largest |lateral| error.

    Keys: ``rmse`` and ``mae`` (each with ``lon lat z yaw pitch roll``), ``frames``, ``max_lat``.
    """
    err = pose_error(T_gt, T_est)
    out = error_statistics(err)
    out["frames"] = int(np.size(err.lat))
    out["max_lat"] = float(np.max(np.abs(err.lat))) if np.size(err.lat) else float("nan")
    return out


def errors_along(T_gt: np.ndarray, T_est: np.ndarray) -> PoseError:
    return pose_error(T_gt, T_est)
