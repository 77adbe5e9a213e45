"""Several first poses along the road, each with its own pose graph, until the images choose.

A GNSS-grade start found again by the global search (:func:`~sparseloc.backend.start.searched_start`)
is right across the road but can be metres off along it where the first seconds show no light
and no corner; the pose graph then puts that error into the odometry scale at the first turn and
turns it into a lateral one. :class:`StartHypotheses` runs the searched start moved along the
road by each of a few shifts side by side, scores every hypothesis's pose on each image
(:func:`image_fit`, summed), and drops those that fall behind the best by more than a margin,
until one is left or time is up (docs/backend.md, "Recovery").

Until then :meth:`StartHypotheses.step` returns the estimate of the hypothesis fitting best *so
far* (what a car knows at that frame); ``localize`` writes the kept hypothesis's own pose graph
from the first frame on, so the poses before the decision (``decided_frame`` in
``metrics.json``'s ``start_hypotheses``) are revised once it is made.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..costmap import build_costmap
from ..geometry import matrices_from_xyz_ypr
from ..maps import MapIndex
from ..observation import PerceptionOutput
from .localizer import Localizer, LocalizerConfig, PoseEstimate
from .search import FINE_SIGMA_PX, candidate_points, lane_term, objective, occlusion_mask


@dataclass(frozen=True)
class HypothesesConfig:
    """``shifts_m``: the start moved this far along the road (forward +), one pose graph each.
    A hypothesis is dropped when its summed fit exceeds the best's by ``margin`` (in units of
    :func:`image_fit`; on tuning drive 12 the hypotheses that lose the lane at the first turn
    fall that far behind within it); after ``max_s`` seconds the best is kept. ``fit_cap``: one
    image's fit is at most this (also a pose that sees too few border points). ``lane_weight``:
    the ego-lane term in the fit. Steps of 1 m against 2 m: docs/backend.md, "Recovery"."""

    shifts_m: tuple[float, ...] = (-4.0, -3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0, 4.0)
    margin: float = 100.0
    max_s: float = 60.0
    fit_cap: float = 30.0
    lane_weight: float = 1.0


def shifted_along(T_world_vehicle: np.ndarray, shifts_m) -> np.ndarray:
    """(S,4,4) the pose moved ``shifts_m`` (S,) m along its own forward axis."""
    s = np.asarray(shifts_m, dtype=float).reshape(-1)
    xyz = np.stack([s, np.zeros_like(s), np.zeros_like(s)], axis=1)
    return np.asarray(T_world_vehicle, float)[None] @ matrices_from_xyz_ypr(xyz, np.zeros((len(s), 3)))


def image_fit(index: MapIndex, camera, perception: PerceptionOutput, T_world_vehicle: np.ndarray,
              config: LocalizerConfig, lane_weight: float, cap: float) -> np.ndarray:
    """(H,) how badly one image fits each pose (4,4) of ``T_world_vehicle`` (H,4,4): the
    single-image :func:`~sparseloc.backend.search.objective` without a prior (the mean robust
    border cost on the fine cost map, times the image's effective points) plus the ego-lane
    :func:`~sparseloc.backend.search.lane_term`, at most ``cap`` (also where a pose sees too few
    border points)."""
    T = np.asarray(T_world_vehicle, dtype=float).reshape(-1, 4, 4)
    cm = build_costmap(perception, config.costmap, config.costmap_config)
    spread = float(np.max(np.linalg.norm(T[:, :2, 3] - T[:1, :2, 3], axis=1)))
    pts = candidate_points(index, camera, T[0], config.border_range + spread + 2.0)
    fit = (objective(pts, T, camera, cm, T[0], np.ones(6), config, FINE_SIGMA_PX, prior_weight=0.0,
                     road=occlusion_mask(perception, config))
           + lane_term(index, T, camera, perception, config, lane_weight))
    return np.minimum(np.nan_to_num(fit, nan=cap, posinf=cap), cap)


@dataclass
class StartHypotheses:
    """The hypotheses of one run; ``step`` like :meth:`Localizer.step`, returning the estimate
    of the best-fitting live hypothesis. ``fit``: {shift: summed fit}; ``dropped``: {shift:
    (frame, reason)}; ``history``: {shift: [(PoseEstimate, scale, yaw bias) of each frame]}
    while it was live (the kept one's is its whole pose graph's since the start)."""

    localizers: dict[float, Localizer]
    index: MapIndex
    config: HypothesesConfig
    t_start: float
    fit: dict[float, float] = field(default_factory=dict)
    history: dict[float, list] = field(default_factory=dict)
    dropped: dict[float, tuple[int, str]] = field(default_factory=dict)
    frames: int = 0

    @classmethod
    def start(cls, make_localizer, index: MapIndex, timestamp: float, T_start: np.ndarray,
              sigma: np.ndarray, config: HypothesesConfig = HypothesesConfig()) -> StartHypotheses:
        """One localizer (``make_localizer()``) per shift of ``T_start``, each initialised with
        ``sigma``."""
        locs = {}
        for s, T in zip(config.shifts_m, shifted_along(T_start, config.shifts_m)):
            locs[float(s)] = loc = make_localizer()
            loc.initialize(timestamp, T, sigma)
        return cls(locs, index, config, float(timestamp), {s: 0.0 for s in locs})

    @property
    def live(self) -> list[float]:
        return [s for s in self.localizers if s not in self.dropped]

    @property
    def best(self) -> float:
        return min(self.live, key=lambda s: (self.fit[s], abs(s)))

    @property
    def resolved(self) -> bool:
        return len(self.live) == 1

    @property
    def localizer(self) -> Localizer:
        """The best live hypothesis's localizer."""
        return self.localizers[self.best]

    @property
    def scale(self) -> float:
        return self.localizer.scale

    @property
    def yaw_bias(self) -> float:
        return self.localizer.yaw_bias

    def step(self, timestamp: float, perception: PerceptionOutput | None, odometry, odometry_sigma=None
             ) -> PoseEstimate:
        live = self.live
        est = {s: self.localizers[s].step(timestamp, perception, odometry, odometry_sigma) for s in live}
        k = self.frames
        self.frames += 1
        if len(live) == 1:
            return est[live[0]]
        for s in live:
            loc = self.localizers[s]
            self.history.setdefault(s, []).append((est[s], loc.scale, loc.yaw_bias))
        loc0 = self.localizers[live[0]]
        if perception is not None:
            T = np.stack([est[s].pose for s in live])
            f = image_fit(self.index, loc0.camera, perception, T, loc0.config, self.config.lane_weight,
                          self.config.fit_cap)
            for s, v in zip(live, f):
                self.fit[s] += float(v)
        best = self.best
        for s in live:
            gap = self.fit[s] - self.fit[best]
            if gap > self.config.margin:
                self.dropped[s] = (k, f"fits {gap:.0f} worse than {best:+g} m")
        if timestamp - self.t_start >= self.config.max_s:
            for s in self.live:
                if s != best:
                    self.dropped[s] = (k, f"{self.config.max_s:.0f} s passed; {best:+g} m fits best")
        return est[best]

    def summary(self) -> dict:
        """What metrics.json records: the shifts, the one kept (the best so far while others are
        live: ``undecided_m``, ``decided_frame`` None), and when and why each other was dropped."""
        decided = max((k for k, _ in self.dropped.values()), default=None) if self.resolved else None
        return {"shifts_m": list(self.localizers), "kept_m": self.best, "decided_frame": decided,
                "undecided_m": [s for s in self.live if s != self.best],
                "fit": {f"{s:+g}": round(v, 1) for s, v in self.fit.items()},
                "dropped": {f"{s:+g}": {"frame": k, "reason": r} for s, (k, r) in sorted(self.dropped.items())}}


__all__ = ["HypothesesConfig", "StartHypotheses", "image_fit", "shifted_along"]
