"""A drive sequence as every later stage reads it, whatever format it came from."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..geometry import PinholeCamera
from ..maps import GeoOrigin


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
class OdometryModel:
    """Noise of the emulated odometry (SI units; α in Thrun's convention)."""

    alpha: tuple[float, float, float, float, float, float] = (2.5e-4, 1e-4, 2e-7, 1e-4, 1e-7, 1e-5)
    scale_bias: float = 0.015        # b_v, relative
    yaw_rate_bias: float = np.radians(0.02)   # b_ω, rad/s
    sigma_z: float = 0.005           # m per step
    sigma_pitch: float = np.radians(0.05)     # rad per step
    sigma_roll: float = np.radians(0.05)
    pitch_rate_bias: float = 0.0     # rad/s: a pitch gyro's bias (a car without a calibrated IMU)

    def __post_init__(self) -> None:
        vals = [*self.alpha, self.scale_bias, self.yaw_rate_bias, self.sigma_z, self.sigma_pitch,
                self.sigma_roll, self.pitch_rate_bias]
        if len(self.alpha) != 6 or not all(np.isfinite(vals)) or min(self.alpha) < 0:
            raise ValueError(f"odometry model needs six non-negative alphas and finite biases, got {self}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["alpha"] = list(self.alpha)
        if not self.pitch_rate_bias:   # files and manifests of the models before it stay the same
            del d["pitch_rate_bias"]
        return d

    def step_sigma(self, v: float, omega: float, dt: float) -> np.ndarray:
        """(6,) standard deviation of one step's [ω (rad), v (m)] in GTSAM tangent order, for a
        step of duration ``dt`` at speed ``v`` and yaw rate ``omega`` (random part plus bias)."""
        a = self.alpha
        sv = np.sqrt(a[0] * v**2 + a[1] * omega**2) * dt + abs(self.scale_bias * v * dt)
        sw = np.sqrt(a[2] * v**2 + a[3] * omega**2) * dt + abs(self.yaw_rate_bias * dt)
        sg = np.sqrt(a[4] * v**2 + a[5] * omega**2) * dt
        # floors keep the information finite when the car stands still
        sp = self.sigma_pitch + abs(self.pitch_rate_bias * dt) if self.pitch_rate_bias else self.sigma_pitch
        return np.array([max(self.sigma_roll, 5e-4), max(sp, 5e-4), max(np.hypot(sw, sg), 5e-4),
                         max(sv, 5e-3), max(abs(v * dt) * sw / 2.0, 5e-3), max(self.sigma_z, 5e-3)])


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
