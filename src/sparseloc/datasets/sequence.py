"""A drive sequence as every later stage reads it, whatever format it came from."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING
from pathlib import Path

import numpy as np

from ..geometry import PinholeCamera
from ..maps import GeoOrigin

if TYPE_CHECKING:   # the model lives with the emulation, which reads Sequence
    from .motion import OdometryModel


@dataclass(frozen=True)
class Odometry:
    """Relative vehicle motion between consecutive frames.

    Attributes:
        t_from: (M,) timestamp of the frame each motion starts at (s).
        t_to: (M,) timestamp of the frame it ends at (s).
        deltas: (M,4,4) measured ``T_vehicle(t_from)_vehicle(t_to)``.
        sigma: (6,) standard deviation per frame step of [ω (rad), v (m)] in GTSAM's
            tangent order, as a guide for the odometry factor's noise model, or None.
    """

    t_from: np.ndarray
    t_to: np.ndarray
    deltas: np.ndarray
    sigma: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.deltas)


@dataclass(frozen=True)
class Sequence:
    """One continuous drive: frames in time order with their camera, odometry and truth.

    Attributes:
        root: folder of the dataset.
        timestamps: (N,) frame times in seconds, strictly increasing.
        images: N image paths (absolute).
        camera: intrinsics and ``T_vehicle_camera`` (one camera for the whole drive).
        T_world_vehicle: (N,4,4) ground-truth poses (the ego poses of the format), or None.
        scene: (N,) index of the scene each frame came from (scenes are stitched by time).
        odometry: measured relative motion, or None when the dataset has none.
        odometry_model: the noise model the odometry file states (``# model:`` header; the
            simulator's), or None.
        map_path: the Lanelet2 map that goes with the drive, when the dataset names one.
        map_origin: geographic origin of the world frame of the poses, when known.
    """

    root: Path
    timestamps: np.ndarray
    images: list[Path]
    camera: PinholeCamera
    T_world_vehicle: np.ndarray | None
    scene: np.ndarray
    odometry: Odometry | None = None
    odometry_model: OdometryModel | None = None
    map_path: Path | None = None
    map_origin: GeoOrigin | None = None

    def __len__(self) -> int:
        return len(self.timestamps)
