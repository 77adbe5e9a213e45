"""Traffic-light map matching (Petek et al. 2022, §4): map lights ↔ detected boxes, kept until passed.

Every map light the caller considers visible is reprojected with the current pose estimate; the
cost of a (light, detection) pair is the pixel distance between the reprojected light centre and
the detected box centre. Distant lights barely move in the image under small pose errors, so a
light is associated as early as its detection appears (~50 m) and the association is then
*tracked* frame to frame until the car has passed the light, independent of how far the pose
estimate has drifted meanwhile.

One frame (:meth:`LightMatcher.associate`):

1. Detections with a score below ``min_score`` (or a non-finite box) are ignored. Lights behind
   the camera or farther than ``max_range`` (horizontal, from the camera) are ignored; the track
   of a light that is ignored or not passed in any more (it has been passed) ends.
2. **Tracks first.** Each live track predicts where its detection is now, under two hypotheses,
   and a detection is scored by its distance to the nearer one:

   - *pose*: last detected centre + change of the light's reprojection since that detection
     (ego motion compensated through the pose estimates);
   - *image*: last detected centre + the detection's own image velocity × frames since
     (constant velocity in the image, independent of the pose estimate).

   The first is right while the estimates are consistent, even close to a light, where it moves
   tens of pixels per frame; the second is right when the estimate jumps (a bad frame shifts
   every reprojection by tens of pixels, the detections do not move). Pairs within
   ``track_gate_px`` are assigned one-to-one (below). A live track is continued *only* this way:
   its light is not re-associated by reprojection while the track lives, so a jumping estimate
   cannot pull the light onto another detection. A track without a detection this frame ages:
   it survives up to ``max_missed`` frames in a row without one and ends at the next miss.
3. **New associations** for lights without a live track, with the detections no track took:
   cost = distance from the reprojected centre, gated per light (:func:`association_gates`),
   assigned one-to-one; each new pair starts a track.

Assignment. Both stages use :func:`gated_assignment`: ``scipy.optimize.linear_sum_assignment``
on the cost matrix with pairs outside the gate made prohibitively expensive, which maximises
the number of gated pairs first and then minimises their summed pixel distance. It is preferred
to greedy nearest-first because the dominant error, a common image shift s of all reprojections
(a yaw / pitch error, distant lights), never makes a wrong assignment cheaper: for a permutation
σ of lights with true positions p_i, Σ_i |p_i − p_σ(i) + s| ≥ |Σ_i (p_i − p_σ(i) + s)| = n|s|,
the cost of the right one. Greedy gives two lights 20 px apart under a 15 px shift the swapped
pair (it takes the 5 px pair first, then is forced into 35 px).

Gates (defaults, for the 640 px / 70° class of camera the simulator and the paper's Lyft
images use, f ≈ 460 px):

- ``gate_px = 30``: the part that does not shrink with distance: rotation error (3° yaw ≈ 24 px
  at f = 457 px), box-centre noise (σ ≈ 1 px) and map error (0.3 m at 50 m ≈ 3 px).
- ``gate_m = 2.0``: translation error perpendicular to the line of sight, metres; it adds
  f · gate_m / depth pixels, i.e. the gate grows with the light's projected size (18 px at
  50 m, 46 px at 20 m). A 1.5 m lateral / 3° yaw error moves a light at 50 m by ≈ 38 px; its
  gate there is ≈ 49 px.
- ``gate_sigma = 3``: when the caller passes ``pose_sigma_px`` (the reprojection standard
  deviation of each light from the pose covariance), the gate is widened to gate_sigma · σ where
  that is larger. It only widens: a fixed-lag smoother's marginals tend to be over-confident,
  and a gate too narrow loses the early association the method relies on.
- ``track_gate_px = 25``: unexplained frame-to-frame motion of a tracked detection; the
  prediction error of the better hypothesis is a few pixels (detection noise, inconsistency of
  consecutive estimates), and it stays well below the ~50 px separation of neighbouring lights
  at 50 m.
- ``max_missed = 3``: frames (0.3 s at 10 Hz): a missed detection or short occlusion keeps the
  track; a wrong association (a false positive that vanishes) frees its light soon.
- ``min_score = 0.5``: the usual Faster R-CNN display threshold; false positives that pass it are
  left to the gates.

The matcher is the only stateful object here; call :meth:`LightMatcher.associate` once per
frame, also with no lights or no detections, so tracks age and end.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from types import MappingProxyType

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..geometry import PinholeCamera
from ..geometry.se3 import as_matrix
from ..maps.model import TrafficLight
from ..observation import Detections

_MAX_GATE_PX = 1e6   # gates are clipped here so the assignment's penalty stays finite


@dataclass(frozen=True)
class MatcherConfig:
    """Gates of the traffic-light matcher (see the module docstring for the values).

    Attributes:
        gate_px: distance-independent part of the new-association gate (px).
        gate_m: metric translation uncertainty; adds f · gate_m / depth px to the gate.
        gate_sigma: with ``pose_sigma_px``, the gate is at least gate_sigma · σ (px).
        track_gate_px: max distance of a tracked light's detection from its prediction (px).
        max_missed: frames in a row a track survives without a detection (it ends at the next).
        min_score: detections scoring below this are ignored.
        max_range: lights farther than this from the camera (horizontal, m) are ignored.
        min_depth: lights closer than this along the optical axis (m) count as passed.
    """

    gate_px: float = 30.0
    track_gate_px: float = 25.0
    max_missed: int = 3
    min_score: float = 0.5
    max_range: float = 80.0
    gate_m: float = 2.0
    gate_sigma: float = 3.0
    min_depth: float = 0.5

    def __post_init__(self) -> None:
        for name in ("gate_px", "track_gate_px", "max_range", "min_depth"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"matcher: {name} must be positive and finite, got {v}")
        for name in ("gate_m", "gate_sigma"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"matcher: {name} must be non-negative and finite, got {v}")
        if int(self.max_missed) != self.max_missed or self.max_missed < 0:
            raise ValueError(f"matcher: max_missed must be a non-negative integer, got {self.max_missed}")
        if not np.isfinite(self.min_score):
            raise ValueError(f"matcher: min_score must be finite, got {self.min_score}")


@dataclass(frozen=True)
class LightAssociation:
    """One map light associated with one detection in the current frame.

    Attributes:
        light_id: id of the map light.
        detection: index into the frame's :class:`Detections`.
        center: (2,) detected box centre (u, v), px.
        center_var: (2,) variance of the centre (px²) from the total (aleatoric + epistemic)
            box-edge variances, see :func:`box_center_variance`.
        tracked: continued from an earlier frame (False: a new association).
    """

    light_id: int
    detection: int
    center: np.ndarray
    center_var: np.ndarray
    tracked: bool


@dataclass(frozen=True, eq=False)
class LightTrack:
    """What is kept about an associated light between frames.

    Attributes:
        light_id: id of the map light.
        center: (2,) detected centre when last detected (px).
        velocity: (2,) image velocity of the detection (px / frame); zero for a new track.
        uv: (2,) reprojection of the light (with that frame's pose estimate) when last detected.
        missed: frames since the last detection (0: detected in the last frame).
        hits: frames with a detection since the track started.
    """

    light_id: int
    center: np.ndarray
    velocity: np.ndarray
    uv: np.ndarray
    missed: int = 0
    hits: int = 1


def box_center_variance(variance: np.ndarray) -> np.ndarray:
    """(N,2) variance of box centres from (N,4) per-edge variances (x_min, y_min, x_max, y_max).

    The centre is the mean of two edges; with independent edges
    var_u = (var_x_min + var_x_max) / 4 and var_v = (var_y_min + var_y_max) / 4.
    """
    V = np.asarray(variance, dtype=float).reshape(-1, 4)
    return 0.25 * np.stack([V[:, 0] + V[:, 2], V[:, 1] + V[:, 3]], axis=1)


def pairwise_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(A,B) Euclidean distances between pixel positions a (A,2) and b (B,2)."""
    a = np.asarray(a, dtype=float).reshape(-1, 2)
    b = np.asarray(b, dtype=float).reshape(-1, 2)
    return np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)


def gated_assignment(cost: np.ndarray, gate) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one assignment of rows to columns using only pairs with ``cost < gate``.

    Maximises the number of gated pairs, then minimises their summed cost (pairs outside the
    gate get a penalty larger than any sum of gated costs; they are dropped afterwards).

    Args:
        cost: (R,C) non-negative costs; NaN counts as outside the gate.
        gate: scalar or (R,) gate per row.
    Returns:
        rows (M,), cols (M,): the assigned pairs, rows increasing.
    """
    C = np.asarray(cost, dtype=float)
    if C.ndim != 2 or C.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    g = np.minimum(np.broadcast_to(np.asarray(gate, dtype=float), (C.shape[0],)), _MAX_GATE_PX)
    ok = np.isfinite(C) & (C < g[:, None])
    if not ok.any():
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    penalty = (min(C.shape) + 1) * float(np.max(np.where(ok, C, 0.0))) + 1.0
    rows, cols = linear_sum_assignment(np.where(ok, C, penalty))
    keep = ok[rows, cols]
    return rows[keep].astype(np.int64), cols[keep].astype(np.int64)


def association_gates(depth: np.ndarray, focal: float, config: MatcherConfig,
                      pose_sigma_px=None) -> np.ndarray:
    """(L,) new-association gates (px) for lights at camera depths ``depth`` (L,).

    gate = gate_px + focal · gate_m / depth, widened to gate_sigma · pose_sigma_px where that is
    larger; ``pose_sigma_px`` is None, a scalar, or (L,).
    """
    d = np.maximum(np.asarray(depth, dtype=float).reshape(-1), config.min_depth)
    gate = config.gate_px + focal * config.gate_m / d
    if pose_sigma_px is not None:
        s = np.asarray(pose_sigma_px, dtype=float)
        if s.ndim > 1 or (s.ndim == 1 and len(s) != len(d)):
            raise ValueError(f"matcher: pose_sigma_px must be a scalar or ({len(d)},), got shape {s.shape}")
        s = np.minimum(np.where(np.isnan(s), 0.0, s), _MAX_GATE_PX)   # NaN: the prior gate stands
        gate = np.maximum(gate, config.gate_sigma * np.broadcast_to(s, d.shape))
    return np.minimum(gate, _MAX_GATE_PX)


def predict_track(track: LightTrack, uv_now: np.ndarray) -> np.ndarray:
    """(2,2) predicted detection centre of a track: rows = pose hypothesis, image hypothesis.

    Pose: last centre + (reprojection now − reprojection when last detected). Image: last
    centre + velocity · frames since the last detection.
    """
    frames = track.missed + 1
    return np.stack([track.center + (np.asarray(uv_now, dtype=float) - track.uv),
                     track.center + track.velocity * frames])


def track_costs(tracks: Sequence[LightTrack], uv_now: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """(T,D) distance of each detection centre (D,2) to the nearer prediction of each track.

    ``uv_now`` (T,2) are the tracks' lights reprojected with the current pose estimate.
    """
    out = np.full((len(tracks), len(centers)), np.inf)
    for i, (t, uv) in enumerate(zip(tracks, np.asarray(uv_now, dtype=float).reshape(-1, 2))):
        out[i] = pairwise_distances(predict_track(t, uv), centers).min(axis=0)
    return out


def usable_detections(detections: Detections, min_score: float) -> np.ndarray:
    """Indices (M,) of detections scoring ≥ ``min_score`` with finite centres and variances."""
    if len(detections) == 0:
        return np.zeros(0, dtype=np.int64)
    ok = (np.asarray(detections.scores) >= min_score)
    ok &= np.all(np.isfinite(detections.boxes), axis=1)
    ok &= np.all(np.isfinite(detections.variance), axis=1)
    return np.flatnonzero(ok).astype(np.int64)


class LightMatcher:
    """Associates map traffic lights with detections frame by frame and keeps the associations.

    Deterministic: the same sequence of calls gives the same associations. State: one
    :class:`LightTrack` per associated light, by light id (:attr:`tracks`).
    """

    def __init__(self, config: MatcherConfig = MatcherConfig()):
        self.config = config
        self._tracks: dict[int, LightTrack] = {}

    @property
    def tracks(self) -> Mapping[int, LightTrack]:
        """Live tracks by light id (read-only view)."""
        return MappingProxyType(self._tracks)

    def reset(self) -> None:
        """Forget every track (a new sequence, or a relocalization)."""
        self._tracks = {}

    def associate(self, T_world_vehicle, camera: PinholeCamera, lights: Sequence[TrafficLight],
                  detections: Detections, *, pose_sigma_px=None) -> list[LightAssociation]:
        """Associations of this frame, in the order of ``lights``.

        Args:
            T_world_vehicle: current pose estimate (Pose3 or 4×4).
            camera: the camera the detections come from.
            lights: map lights to consider (``MapIndex.visible(...).lights``); a tracked light
                missing here has been passed and its track ends.
            detections: this frame's boxes (N of them); ``detection`` indexes into them.
            pose_sigma_px: optional reprojection std (px) of each light from the pose
                uncertainty, scalar or (len(lights),); only widens the new-association gates.
        """
        cfg = self.config
        lights = _unique_by_id(lights)
        sigma = _per_light(pose_sigma_px, len(lights))
        uv, depth, keep = _reproject(lights, camera, T_world_vehicle, cfg)
        lights = [t for t, k in zip(lights, keep) if k]
        uv, depth = uv[keep], depth[keep]
        sigma = None if sigma is None else sigma[keep]
        ids = [t.id for t in lights]
        # Tracks of lights passed (no longer considered) end.
        tracks = {i: self._tracks[i] for i in ids if i in self._tracks}

        det_idx = usable_detections(detections, cfg.min_score)
        centers = detections.centers[det_idx] if len(det_idx) else np.zeros((0, 2))
        free = np.ones(len(det_idx), dtype=bool)
        matched: dict[int, tuple[int, bool]] = {}   # light position -> (usable det, tracked)

        # 1. Tracks: nearest to the predicted detection, one-to-one, within track_gate_px.
        tracked_pos = [p for p, i in enumerate(ids) if i in tracks]
        if tracked_pos and len(det_idx):
            cost = track_costs([tracks[ids[p]] for p in tracked_pos], uv[tracked_pos], centers)
            r, c = gated_assignment(cost, cfg.track_gate_px)
            for ri, ci in zip(r, c):
                matched[tracked_pos[ri]] = (int(ci), True)
                free[ci] = False

        # 2. New associations: lights without a live track, detections no track took.
        new_pos = [p for p, i in enumerate(ids) if i not in tracks]
        free_idx = np.flatnonzero(free)
        if new_pos and len(free_idx):
            focal = 0.5 * (camera.K[0, 0] + camera.K[1, 1])
            gates = association_gates(depth[new_pos], focal, cfg,
                                      None if sigma is None else sigma[new_pos])
            cost = pairwise_distances(uv[new_pos], centers[free_idx])
            r, c = gated_assignment(cost, gates)
            for ri, ci in zip(r, c):
                matched[new_pos[ri]] = (int(free_idx[ci]), False)

        # 3. Update the tracks and build the associations in the order of ``lights``.
        center_var = box_center_variance(detections.variance[det_idx]) if len(det_idx) else None
        out: list[LightAssociation] = []
        new_tracks: dict[int, LightTrack] = {}
        for p, lid in enumerate(ids):
            if p in matched:
                k, tracked = matched[p]
                ctr = centers[k].copy()
                new_tracks[lid] = (_continue(tracks[lid], ctr, uv[p]) if tracked
                                   else LightTrack(lid, ctr, np.zeros(2), uv[p].copy()))
                out.append(LightAssociation(lid, int(det_idx[k]), ctr, center_var[k].copy(), tracked))
            elif lid in tracks and tracks[lid].missed < cfg.max_missed:
                new_tracks[lid] = replace(tracks[lid], missed=tracks[lid].missed + 1)
        self._tracks = new_tracks
        return out


def _continue(track: LightTrack, center: np.ndarray, uv: np.ndarray) -> LightTrack:
    """The track after a detection at ``center`` (2,), light reprojected at ``uv`` (2,)."""
    velocity = (center - track.center) / (track.missed + 1)
    return LightTrack(track.light_id, center, velocity, np.asarray(uv, dtype=float).copy(),
                      missed=0, hits=track.hits + 1)


def _unique_by_id(lights: Sequence[TrafficLight]) -> list[TrafficLight]:
    seen: set[int] = set()
    out = []
    for t in lights or ():
        if t.id not in seen:
            seen.add(t.id)
            out.append(t)
    return out


def _per_light(pose_sigma_px, n: int) -> np.ndarray | None:
    """(n,) per-light pose sigma from None, a scalar, or (n,)."""
    if pose_sigma_px is None:
        return None
    s = np.asarray(pose_sigma_px, dtype=float)
    if s.ndim == 0:
        return np.full(n, float(s))
    if s.shape != (n,):
        raise ValueError(f"matcher: pose_sigma_px must be a scalar or ({n},), got shape {s.shape}")
    return s


def _reproject(lights: Sequence[TrafficLight], camera: PinholeCamera, T_world_vehicle,
               cfg: MatcherConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Light centres projected: uv (L,2), depth (L,), and (L,) in front and within range."""
    if not lights:
        return np.zeros((0, 2)), np.zeros(0), np.zeros(0, dtype=bool)
    X = np.stack([t.center for t in lights])
    T = as_matrix(T_world_vehicle)
    proj = camera.project(X, T, min_depth=cfg.min_depth)
    cam_xy = camera.T_world_camera(T)[:2, 3]
    in_range = np.linalg.norm(X[:, :2] - cam_xy, axis=1) <= cfg.max_range
    keep = (proj.depth > cfg.min_depth) & in_range & np.all(np.isfinite(proj.uv), axis=1)
    return proj.uv, proj.depth, keep
