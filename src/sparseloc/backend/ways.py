"""The way ahead's unpainted bounds for one pose (``LocalizerConfig.route_bounds``).

At a junction the image's clearest lines are the edges of the direct drivable area along the
route's connector, whose bounds the map has but unpainted (``virtual``). Which connector is the
route's one image does not say: each way the car can take is tried
(:meth:`~sparseloc.maps.MapIndex.ways_ahead`) and the one that fits the cost map best is kept.
The vectorised form for many poses is :func:`sparseloc.backend.search.border_fit`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..geometry import PinholeCamera, as_matrix, as_pose3
from ..maps import MapIndex
from .factors import lane_border_error

if TYPE_CHECKING:
    from .localizer import LocalizerConfig


def in_view(points: np.ndarray, camera: PinholeCamera, T_world_vehicle,
            config: LocalizerConfig) -> tuple[np.ndarray, np.ndarray]:
    """Which of the (K,3) world points the pose sees as :meth:`MapIndex.visible` sees border
    points — in front, ``config.image_margin`` px inside the image, within ``config.border_range``
    m (horizontally) of the camera — (K,) bool, and their pixels (K,2)."""
    T = as_matrix(T_world_vehicle)
    if not len(points):
        return np.zeros(0, bool), np.zeros((0, 2))
    c = camera.T_world_camera(T)[:2, 3]
    proj = camera.project(points, T, margin=config.image_margin)
    return proj.valid & (np.linalg.norm(points[:, :2] - c, axis=1) <= config.border_range), proj.uv


def best_way(hd_index: MapIndex, camera: PinholeCamera, T_world_vehicle, points: np.ndarray, cm,
             sigma: float, config: LocalizerConfig) -> np.ndarray:
    """The unpainted bounds (K,3) of the way ahead (:meth:`MapIndex.ways_ahead` of the lanelet
    the pose stands in) that fits the cost map best together with the visible border ``points``
    (M,3): least mean robust cost (:func:`~sparseloc.backend.factors.lane_border_error`) over
    both, each way's points :func:`in_view`. At a junction the image's direct area follows one
    branch, the route's. None in view, or no lanelet: an empty array."""
    T = as_matrix(T_world_vehicle)
    best, best_cost = np.zeros((0, 3)), np.inf
    lane = int(hd_index.lanelets_at(T[None])[0])
    if lane < 0:
        return best
    r, _ = lane_border_error(as_pose3(T), points, camera, cm, cm.cap, sigma, config.lane_cauchy_k)
    base = float(np.sum(r**2))
    for P in hd_index.ways_ahead(lane):
        seen, _ = in_view(P, camera, T, config)
        if not seen.any():
            continue
        rw, _ = lane_border_error(as_pose3(T), P[seen], camera, cm, cm.cap, sigma, config.lane_cauchy_k)
        cost = (base + float(np.sum(rw**2))) / (len(points) + int(seen.sum()))
        if cost < best_cost:
            best, best_cost = P, cost
    return best
