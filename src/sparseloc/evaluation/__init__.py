"""Evaluation: trajectories (TUM / KITTI files), pose-error metrics and their plots."""

from .metrics import errors_along, trajectory_metrics
from .trajectory import read_tum, write_kitti, write_tum

__all__ = ["errors_along", "trajectory_metrics", "read_tum", "write_kitti", "write_tum"]
