"""Other road users as occluders: a lead car in the ego lane and cars on their own routes."""

from __future__ import annotations

import numpy as np

from .drive import Drive, DriveConfig, is_street, plan_route
from .lanegraph import LaneGraph
from .world import Box3d

CAR_SIZE = np.array([4.5, 1.85, 1.55])


def _car_colors(rng, n):
    palette = np.array([(200, 200, 205), (30, 30, 35), (120, 125, 130), (160, 20, 25),
                        (20, 50, 120), (235, 235, 230), (90, 60, 40), (40, 90, 60)])
    return [tuple(int(v) for v in np.clip(palette[rng.integers(len(palette))] + rng.integers(-12, 12, 3), 0, 255))
            for _ in range(n)]


def _pose_on(path: np.ndarray, s: float) -> tuple[np.ndarray, float]:
    """Point (3,) and heading at distance ``s`` along a 0.25 m path."""
    i = int(np.clip(s / 0.25, 0, len(path) - 2))
    d = path[min(i + 4, len(path) - 1), :2] - path[max(i - 4, 0), :2]
    return path[i], float(np.arctan2(d[1], d[0]))


class Traffic:
    """Moving cars for each frame of a drive; deterministic for a seed.

    A lead car keeps 12–35 m ahead of the ego car on its own path while both are on a street
    (it is not shown while the ego car slows for an intersection), and ``n_cars`` cars drive
    their own random routes at constant speed. Cars never come within ``clearance`` m of the
    ego car.

    ``heavy`` (the ``traffic=heavy`` condition of :mod:`sparseloc.sim.conditions`): six times
    the cars, allowed to within 5 m of the ego car, and a queue of three lead cars 11–13 m apart
    always ahead on streets, so that cars hide much of the lane borders.
    """

    def __init__(self, graph: LaneGraph, drive: Drive, seed: int = 0, n_cars: int | None = None,
                 clearance: float | None = None, heavy: bool = False):
        rng = np.random.default_rng(seed)
        self.drive = drive
        self.clearance = (5.0 if heavy else 8.0) if clearance is None else clearance
        duration = float(drive.timestamps[-1] - drive.timestamps[0])
        if n_cars is None:
            n_cars = max(4, len(graph.lanelet_ids) // 8) * (6 if heavy else 1)
        self.cars = []
        for color in _car_colors(rng, n_cars):
            v = float(rng.uniform(6.0, 11.0))
            P, _, _ = plan_route(graph, v * duration + 50.0, rng, DriveConfig(lane_change_prob=0.0))
            seg = np.linalg.norm(np.diff(P[:, :2], axis=0), axis=1)
            s = np.concatenate([[0], np.cumsum(seg)])
            t = np.arange(0, s[-1], 0.25)
            path = np.stack([np.interp(t, s, P[:, k]) for k in range(3)], axis=1)
            self.cars.append((path, v, color))
        self.lead_color = _car_colors(rng, 1)[0]
        n = len(drive)
        # a slowly varying gap, and whether a lead car is there at all (minutes-long stretches)
        k = np.arange(n)
        self.gap = 23.0 + 11.0 * np.sin(2 * np.pi * k / max(n / 7.0, 1.0) + rng.uniform(0, 6.3))
        self.lead_on = np.sin(2 * np.pi * k / max(n / 5.0, 1.0) + rng.uniform(0, 6.3)) > 0.0
        self.queue: tuple[float, ...] = ()     # gaps (m) of further lead cars behind the first
        self.queue_colors: list = []
        if heavy:
            self.gap = 0.45 * self.gap + 1.5      # 7–17 m
            self.lead_on[:] = True
            self.queue = (11.0, 24.0)
            self.queue_colors = _car_colors(rng, len(self.queue))
        self._street = {int(i): is_street(graph, int(i)) for i in np.unique(drive.path_lanelet)}

    def boxes(self, k: int) -> list[Box3d]:
        """Cars (as boxes) around the ego car in frame ``k``."""
        d = self.drive
        t = float(d.timestamps[k] - d.timestamps[0])
        ego = d.poses[k, :3, 3]
        out = []
        if self.lead_on[k] and d.speed[k] > 3.0:
            leads = [(self.gap[k], self.lead_color)] + [(self.gap[k] + g, c) for g, c in
                                                       zip(self.queue, self.queue_colors)]
            for gap, color in leads:
                s_lead = d.distance[k] + gap
                i0, i1 = int(d.distance[k] / 0.25), int(min(s_lead / 0.25, len(d.path) - 1))
                if not (i1 > i0 and all(self._street[int(j)] for j in np.unique(d.path_lanelet[i0:i1 + 1]))):
                    break
                p, yaw = _pose_on(d.path, s_lead)
                out.append(self._box(p, yaw, color))
        for path, v, color in self.cars:
            p, yaw = _pose_on(path, v * t)
            dist = np.linalg.norm(p[:2] - ego[:2])
            if self.clearance < dist < 120.0:
                out.append(self._box(p, yaw, color))
        return out

    @staticmethod
    def _box(p, yaw, color) -> Box3d:
        return Box3d(np.array([p[0], p[1], p[2] + CAR_SIZE[2] / 2]), CAR_SIZE.copy(), yaw, color, "car")
