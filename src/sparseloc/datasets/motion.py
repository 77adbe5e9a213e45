"""Wheel odometry: its noise model, and odometry emulated from ground-truth poses with the
velocity motion model (for a drive that comes without any, and for the simulator).

Thrun, Burgard & Fox, *Probabilistic Robotics*, §5.3: between two frames the true planar motion
is summarised as a translational velocity v, a rotational velocity ω and a final rotation γ
(zero for a car). The measurement perturbs them with zero-mean noise whose variance grows with
the motion:

    v̂ = v (1 + b_v) + ε(α1 v² + α2 ω²)
    ω̂ = ω + b_ω + ε(α3 v² + α4 ω²)
    γ̂ = ε(α5 v² + α6 ω²)

where ε(σ²) is Gaussian noise of variance σ². Random noise alone averages out over a drive, but
real wheel odometry drifts: a tyre-radius scale error ``b_v`` (default 1.5 %: the 1–2 %
longitudinal drift of production cars) and a yaw-rate bias ``b_ω`` (default 0.02 °/s) are added
as the two systematic terms. The out-of-plane part of the motion (z, pitch, roll) — which wheels
do not measure, but a car's inertial sensors give well — is passed through with small Gaussian
noise, so that the result is a full 6-DoF relative pose for the pose graph.
"""

from __future__ import annotations


import numpy as np

from ..errors import InputError
from .sequence import Odometry, OdometryModel, Sequence
from ..geometry import inverse, matrices_from_xyz_ypr, rot_to_ypr


def true_velocities(poses: np.ndarray, timestamps: np.ndarray):
    """Per step: v (m/s), ω (rad/s), dt (s) and the 6-DoF relative poses (M,4,4) of a trajectory."""
    D = inverse(poses[:-1]) @ poses[1:]
    dt = np.diff(timestamps)
    ypr = rot_to_ypr(D[:, :3, :3])
    dyaw = ypr[:, 0]
    chord = np.linalg.norm(D[:, :2, 3], axis=1)
    half = dyaw / 2.0
    arc = np.where(np.abs(half) > 1e-9, chord * half / np.sin(np.where(np.abs(half) > 1e-9, half, 1.0)), chord)
    sign = np.sign(D[:, 0, 3])
    v = sign * arc / dt
    return v, dyaw / dt, dt, D


def emulate_odometry(poses: np.ndarray, timestamps: np.ndarray, model: OdometryModel | None = None,
                     seed: int = 0) -> Odometry:
    """Measured relative motion between consecutive ground-truth poses.

    Args:
        poses: (N,4,4) ``T_world_vehicle``.
        timestamps: (N,) strictly increasing seconds.
    Returns:
        :class:`Odometry` with N−1 steps and a representative per-step sigma.
    """
    model = model or OdometryModel()
    poses = np.asarray(poses, dtype=float)
    timestamps = np.asarray(timestamps, dtype=float)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) != len(timestamps) or len(poses) < 2:
        raise ValueError(f"need (N,4,4) poses and (N,) timestamps with N >= 2, got {poses.shape} and {timestamps.shape}")
    if not (np.all(np.isfinite(poses)) and np.all(np.isfinite(timestamps))):
        raise ValueError("poses or timestamps are not finite")
    if np.any(np.diff(timestamps) <= 0):
        raise ValueError("timestamps must be strictly increasing")
    rng = np.random.default_rng(seed)
    v, w, dt, D = true_velocities(poses, timestamps)
    a = model.alpha
    n = len(v)
    v_hat = v * (1 + model.scale_bias) + rng.normal(size=n) * np.sqrt(a[0] * v**2 + a[1] * w**2)
    w_hat = w + model.yaw_rate_bias + rng.normal(size=n) * np.sqrt(a[2] * v**2 + a[3] * w**2)
    g_hat = rng.normal(size=n) * np.sqrt(a[4] * v**2 + a[5] * w**2)
    # planar motion on the arc of (v̂, ω̂) over dt, then the final rotation γ̂
    th = w_hat * dt
    small = np.abs(th) < 1e-9
    r = np.where(small, 0.0, v_hat / np.where(small, 1.0, w_hat))
    dx = np.where(small, v_hat * dt, r * np.sin(th))
    dy = np.where(small, 0.0, r * (1 - np.cos(th)))
    ypr_true = rot_to_ypr(D[:, :3, :3])
    yaw = th + g_hat * dt
    pitch = ypr_true[:, 1] + rng.normal(size=n) * model.sigma_pitch
    if model.pitch_rate_bias:
        pitch = pitch + model.pitch_rate_bias * dt
    roll = ypr_true[:, 2] + rng.normal(size=n) * model.sigma_roll
    dz = D[:, 2, 3] + rng.normal(size=n) * model.sigma_z
    deltas = matrices_from_xyz_ypr(np.column_stack([dx, dy, dz]), np.column_stack([yaw, pitch, roll]))
    moving = np.abs(v) > 0.5
    v_typ = float(np.median(np.abs(v[moving]))) if moving.any() else 0.0
    w_typ = float(np.median(np.abs(w[moving]))) if moving.any() else 0.0
    sigma = model.step_sigma(v_typ, w_typ, float(np.median(dt)))
    return Odometry(t_from=timestamps[:-1].copy(), t_to=timestamps[1:].copy(), deltas=deltas,
                    sigma=sigma)


def integrate(odometry: Odometry, T_start: np.ndarray) -> np.ndarray:
    """Dead reckoning: (M+1,4,4) poses from a start pose and the measured steps."""
    out = np.empty((len(odometry) + 1, 4, 4))
    out[0] = T_start
    for k, d in enumerate(odometry.deltas):
        out[k + 1] = out[k] @ d
    return out


def model_from_header(values: dict | None) -> OdometryModel | None:
    """The :class:`OdometryModel` an odometry file's ``# model:`` header describes (the
    simulator writes one), or None when there is none or it is another tool's."""
    if not values:
        return None
    try:
        return OdometryModel(**{**values, "alpha": tuple(values["alpha"])})
    except (TypeError, KeyError, ValueError):
        return None


def sequence_odometry(seq: Sequence, seed: int = 0) -> tuple[Odometry, OdometryModel, bool]:
    """The sequence's odometry and its noise model (the file's, else the default model), or,
    for a sequence without odometry, odometry emulated from its ground-truth poses with the
    default model; the flag says whether it was emulated."""
    model = seq.odometry_model or OdometryModel()
    if seq.odometry is not None:
        return seq.odometry, model, False
    if seq.T_world_vehicle is None:
        raise InputError(seq.root, "the sequence has neither odometry nor ground-truth poses to emulate it from")
    return emulate_odometry(seq.T_world_vehicle, seq.timestamps, model, seed=seed), model, True


def step_sigmas(odo: Odometry, model: OdometryModel) -> np.ndarray:
    """(M,6) per-step sigmas of the odometry factor from the model at the measured motion."""
    dt = odo.t_to - odo.t_from
    v = np.linalg.norm(odo.deltas[:, :2, 3], axis=1) / dt
    w = rot_to_ypr(odo.deltas[:, :3, :3])[:, 0] / dt
    return np.stack([model.step_sigma(a, b, c) for a, b, c in zip(v, w, dt)])
