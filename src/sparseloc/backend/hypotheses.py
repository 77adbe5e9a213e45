"""Several first poses along and across the road, each with its own pose graph, until the images choose.

A GNSS-grade start found again by the global search (:func:`~sparseloc.backend.start.searched_start`)
is right across the road but can be metres off along it where the first seconds show no light
and no corner; the pose graph then puts that error into the odometry scale at the first turn and
turns it into a lateral one; and it can be a lane over where the first images' lanes look alike.
:class:`StartHypotheses` runs the searched start moved by each of a few offsets (along the road,
and a lane to either side) side by side, scores every hypothesis's pose on each image
(:func:`image_fit`, summed), and drops those that fall behind the best by more than a margin,
until one is left or time is up (docs/backend.md, "Recovery").

Until then :meth:`StartHypotheses.step` returns the estimate of the hypothesis fitting best *so
far* (what a car knows at that frame); ``localize`` writes the kept hypothesis's own pose graph
from the first frame on, so the poses before the decision (``decided_frame`` in
``metrics.json``'s ``start_hypotheses``) are revised once it is made.

The same scoring decides a lane race during a drive (``localize --lane-check``): the window's
pose graph, the ``incumbent``, against one started where a lane check found a better-fitting
pose; there the estimate stays the window's until it is dropped.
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
    """``shifts_m``: the start moved this far along the road (forward +), one pose graph each;
    ``lateral_m`` (left +, about a lane width) each at the shifts ``lateral_along_m`` too.
    A hypothesis is dropped when its summed fit exceeds the best's by ``margin`` (in units of
    :func:`image_fit`; on tuning drive 12 the hypotheses that lose the lane at the first turn
    fall that far behind within it); after ``max_s`` seconds the best is kept. ``fit_cap``: one
    image's fit is at most this (also a pose that sees too few border points). ``lane_weight``:
    the ego-lane term in the fit. Steps of 1 m against 2 m, and the lanes aside: docs/backend.md,
    "Recovery"."""

    shifts_m: tuple[float, ...] = (-4.0, -3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0, 4.0)
    lateral_m: tuple[float, ...] = (-3.5, 3.5)
    lateral_along_m: tuple[float, ...] = (-2.0, 0.0, 2.0)
    margin: float = 100.0
    max_s: float = 60.0
    fit_cap: float = 30.0
    lane_weight: float = 1.0


Offset = tuple[float, float]   # (along, across) m in the start pose's frame: forward +, left +


def offsets(config: HypothesesConfig) -> list[Offset]:
    """The hypotheses' offsets: each shift along the road, then each lateral offset at each of
    its shifts."""
    return ([(float(s), 0.0) for s in config.shifts_m]
            + [(float(a), float(d)) for d in config.lateral_m for a in config.lateral_along_m])


def label(o: Offset) -> str:
    """``+2 m along`` the road, ``+2 m along, -3.5 m across`` beside it."""
    return f"{o[0]:+g} m along" + ("" if o[1] == 0 else f", {o[1]:+g} m across")


def offset_poses(T_world_vehicle: np.ndarray, offsets_m) -> np.ndarray:
    """(S,4,4) the pose moved by each (along, across) of ``offsets_m`` (S,2) m in its own frame."""
    o = np.asarray(offsets_m, dtype=float).reshape(-1, 2)
    xyz = np.concatenate([o, np.zeros((len(o), 1))], axis=1)
    return np.asarray(T_world_vehicle, float)[None] @ matrices_from_xyz_ypr(xyz, np.zeros((len(o), 3)))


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
                     road=occlusion_mask(perception, config), index=index)
           + lane_term(index, T, camera, perception, config, lane_weight))
    return np.minimum(np.nan_to_num(fit, nan=cap, posinf=cap), cap)


@dataclass
class StartHypotheses:
    """The hypotheses of one run; ``step`` like :meth:`Localizer.step`, returning the estimate
    of the best-fitting live hypothesis. ``fit``: {offset: summed fit}; ``dropped``: {offset:
    (frame, reason)}; ``history``: {offset: [(PoseEstimate, scale, yaw bias) of each frame]}
    while two or more were live (the kept one's is then its whole pose graph's since the start).
    ``incumbent``: a hypothesis that is the estimate while it lives and is kept when ``max_s``
    pass (a lane race's window: a rival must pull ``margin`` ahead to replace it); None: the
    best so far is, and the best is kept."""

    localizers: dict[Offset, Localizer]
    index: MapIndex
    config: HypothesesConfig
    t_start: float
    fit: dict[Offset, float] = field(default_factory=dict)
    history: dict[Offset, list] = field(default_factory=dict)
    dropped: dict[Offset, tuple[int, str]] = field(default_factory=dict)
    frames: int = 0
    incumbent: Offset | None = None

    @classmethod
    def start(cls, make_localizer, index: MapIndex, timestamp: float, T_start: np.ndarray,
              sigma: np.ndarray, config: HypothesesConfig = HypothesesConfig()) -> StartHypotheses:
        """One localizer (``make_localizer()``) per offset of ``T_start`` (:func:`offsets`), each
        initialised with ``sigma``."""
        locs = {}
        offs = offsets(config)
        for o, T in zip(offs, offset_poses(T_start, offs)):
            locs[o] = loc = make_localizer()
            loc.initialize(timestamp, T, sigma)
        return cls(locs, index, config, float(timestamp), {s: 0.0 for s in locs})

    @property
    def live(self) -> list[Offset]:
        return [s for s in self.localizers if s not in self.dropped]

    @property
    def best(self) -> Offset:
        return min(self.live, key=lambda s: (self.fit[s], abs(s[1]), abs(s[0])))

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
        """Every live hypothesis's pose graph one frame on; its pose scored on the image; those
        ``margin`` behind the best (all but the best after ``max_s``) dropped. Returns the best's
        estimate."""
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
                self.dropped[s] = (k, f"fits {gap:.0f} worse than {label(best)}")
        keep = self.incumbent if self.incumbent in self.live else self.best
        if timestamp - self.t_start >= self.config.max_s:
            for s in self.live:
                if s != keep:
                    self.dropped[s] = (k, f"{self.config.max_s:.0f} s passed; {label(keep)} kept")
        return est[keep]

    def summary(self) -> dict:
        """What metrics.json records: the offsets [along, across] m, the one kept (the best so far
        while others are live: ``undecided``, ``decided_frame`` None), and when and why each other
        was dropped (keys: :func:`label`)."""
        decided = max((k for k, _ in self.dropped.values()), default=None) if self.resolved else None
        return {"offsets_m": [list(o) for o in self.localizers], "kept": label(self.best),
                "kept_m": list(self.best), "decided_frame": decided,
                "undecided": [label(s) for s in self.live if s != self.best],
                "fit": {label(s): round(v, 1) for s, v in self.fit.items()},
                "dropped": {label(s): {"frame": k, "reason": r} for s, (k, r) in sorted(self.dropped.items())}}


__all__ = ["HypothesesConfig", "Offset", "StartHypotheses", "image_fit", "label", "offset_poses", "offsets"]
