"""Single-image localization trials (the paper's Table I).

Each trial starts from a ground-truth pose perturbed by uniform noise — ±noise_m on lon, lat and
z, ±noise_deg on yaw, pitch and roll, in the vehicle frame — and relocalizes the image with lane
borders only. Success: final |lat| < 0.5 m and |yaw| < 2.5°. Errors are averaged over successes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from ..backend.localizer import LocalizerConfig, localize_single_frame
from ..geometry import matrices_from_xyz_ypr, pose_error

SUCCESS_LAT_M = 0.5
SUCCESS_YAW_DEG = 2.5


@dataclass(frozen=True)
class TrialSummary:
    """One row of Table I."""

    noise_m: float
    noise_deg: float
    costmap: str
    trials: int
    success_rate: float
    lat: float
    z: float
    yaw: float
    pitch: float
    roll: float

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def perturbations(n: int, noise_m: float, noise_deg: float, seed: int) -> np.ndarray:
    """(n,4,4) uniform pose perturbations ``T_gt_start`` in the vehicle frame."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-noise_m, noise_m, (n, 3))
    ypr = np.radians(rng.uniform(-noise_deg, noise_deg, (n, 3)))
    return matrices_from_xyz_ypr(xyz, ypr)


def prior_sigma_for(noise_m: float, noise_deg: float) -> np.ndarray:
    """(6,) [ω rad, v m] sigmas of the start's known uncertainty: uniform ±a has σ = a/√3 (what
    a user's GNSS/IMU prior gives)."""
    return np.concatenate([np.full(3, np.radians(noise_deg)), np.full(3, noise_m)]) / np.sqrt(3.0)


def single_frame_trials(frames, index, camera, config: LocalizerConfig, noise_m: float, noise_deg: float,
                        trials: int, seed: int = 0, progress: bool = False,
                        log: list | None = None) -> TrialSummary:
    """Run ``trials`` relocalizations over ``frames`` (list of (T_gt (4,4), PerceptionOutput)),
    cycling through the frames; returns the Table I row. With ``log`` every trial is appended
    to it as a dict (frame, points, success, and the ground-truth, start and final poses)."""
    D = perturbations(trials, noise_m, noise_deg, seed)
    prior = prior_sigma_for(noise_m, noise_deg)
    name = "D+" if config.costmap == "d+" else "D"
    errs, ok = [], []
    for i in tqdm(range(trials), desc=f"single frame ±{noise_m} m/±{noise_deg}° {name}", unit="trial",
                  disable=not progress, leave=False):
        T_gt, per = frames[i % len(frames)]
        T_start = T_gt @ D[i]
        T, _, n = localize_single_frame(index, camera, per, T_start, config, prior_sigma=prior)
        e = pose_error(T_gt, T)
        good = bool(n > 0 and abs(e.lat) < SUCCESS_LAT_M and abs(np.degrees(e.yaw)) < SUCCESS_YAW_DEG)
        ok.append(good)
        if good:
            errs.append(np.abs(e.as_array(degrees=True)))
        if log is not None:
            log.append({"noise_m": noise_m, "noise_deg": noise_deg, "costmap": name, "trial": i,
                        "frame": int(i % len(frames)), "points": int(n), "success": good,
                        "T_gt": np.asarray(T_gt).ravel().tolist(), "T_start": T_start.ravel().tolist(),
                        "T_final": np.asarray(T).ravel().tolist()})
    E = np.array(errs).reshape(-1, 6)
    mean = E.mean(axis=0) if len(E) else np.full(6, np.nan)
    return TrialSummary(noise_m, noise_deg, name, trials, float(np.mean(ok)), float(mean[1]),
                        float(mean[2]), float(mean[3]), float(mean[4]), float(mean[5]))
