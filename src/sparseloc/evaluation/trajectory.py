"""Trajectories in the TUM and KITTI text formats (readable by ``evo``)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..geometry import pose_matrix, quaternion_from_rotation
from ..errors import InputError


def write_tum(path: str | os.PathLike, timestamps: np.ndarray, poses: np.ndarray) -> Path:
    """``t tx ty tz qx qy qz qw`` per line; poses (N,4,4) ``T_world_vehicle``."""
    path = Path(path)
    lines = []
    for t, T in zip(np.asarray(timestamps, dtype=float), np.asarray(poses, dtype=float)):
        w, x, y, z = quaternion_from_rotation(T[:3, :3])
        tx, ty, tz = T[:3, 3]
        lines.append(" ".join(repr(float(v)) for v in (t, tx, ty, tz, x, y, z, w)))
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)
    return path


def read_tum(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps (N,), poses (N,4,4)) from a TUM file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "trajectory file not found")
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise InputError(path, f"line {i}: expected 8 numbers (t tx ty tz qx qy qz qw), got {len(parts)}")
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise InputError(path, f"line {i}: not a number")
        if not np.all(np.isfinite(vals)):
            raise InputError(path, f"line {i}: value is not finite")
        rows.append(vals)
    A = np.array(rows).reshape(-1, 8)
    poses = np.stack([pose_matrix(a[1:4], (a[7], a[4], a[5], a[6])) for a in A]) if len(A) else np.zeros((0, 4, 4))
    return A[:, 0], poses


def write_kitti(path: str | os.PathLike, poses: np.ndarray) -> Path:
    """First three rows of each pose, row-major, 12 numbers per line."""
    path = Path(path)
    lines = [" ".join(repr(float(v)) for v in T[:3].reshape(-1)) for T in np.asarray(poses, dtype=float)]
    path.write_text("\n".join(lines) + "\n")
    return path
