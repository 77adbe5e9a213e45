"""The occlusion filter of the pose graph and of single images: map border points whose
projection lies farther than a few pixels from any drivable pixel are dropped (a car, a wall or
a hedge hides the road there, and the border the map puts there is not what the image shows)."""

from __future__ import annotations

import math

import cv2
import numpy as np

from ..observation import PerceptionOutput

# OpenCV's 3×3 chamfer approximation of DIST_L2 steps 0.955 px along an axis and 1.3693
# diagonally, so a distance <= D reaches at most D / 0.955 px along each axis
_CHAMFER_AXIAL = 0.955


def on_road(uv: np.ndarray, perception: PerceptionOutput, max_px: float, scale: float = 0.5) -> np.ndarray:
    """(M,) bool: pixels ``uv`` (M,2) within ``max_px`` of drivable area (the occlusion filter):
    :func:`road_distance` at the pixels, on the grid's box around them grown by the farthest
    drivable pixel that can count (the chamfer path to any such pixel stays inside, so the test
    is that of the whole image)."""
    w, h = perception.size
    ws, hs = max(1, round(w * scale)), max(1, round(h * scale))
    iu = np.clip(np.round(uv[:, 0] * scale).astype(int), 0, ws - 1)
    iv = np.clip(np.round(uv[:, 1] * scale).astype(int), 0, hs - 1)
    if not len(iu):
        return np.zeros(0, bool)
    grow = int(math.ceil(max_px * scale / _CHAMFER_AXIAL)) + 1
    box = (max(int(iu.min()) - grow, 0), max(int(iv.min()) - grow, 0),
           min(int(iu.max()) + grow + 1, ws), min(int(iv.max()) + grow + 1, hs))
    dist, _ = road_distance(perception, scale, box)
    return dist[iv - box[1], iu - box[0]] <= max_px * scale


def road_mask(perception: PerceptionOutput, max_px: float, scale: float = 0.5):
    """The test of :func:`on_road` for many pixel sets of one image: a function of pixels
    (...,2) → bool (...) (within ``max_px`` of drivable area), on the whole image's distance
    grid computed once (the global search projects the map from thousands of poses)."""
    dist, s = road_distance(perception, scale)
    hs, ws = dist.shape

    def inside(uv: np.ndarray) -> np.ndarray:
        uv = np.nan_to_num(np.asarray(uv, dtype=float), nan=-1.0)
        iu = np.clip(np.round(uv[..., 0] * s), 0, ws - 1).astype(int)
        iv = np.clip(np.round(uv[..., 1] * s), 0, hs - 1).astype(int)
        return dist[iv, iu] <= max_px * s

    return inside


def road_distance(perception: PerceptionOutput, scale: float = 0.5,
                  box: tuple[int, int, int, int] | None = None) -> tuple[np.ndarray, float]:
    """Distance (px of a ``scale`` grid) of every pixel to the nearest drivable (arg-max direct
    or alternative) pixel, and the scale; ``box`` (x0, y0, x1, y1) of the grid: that part only
    (drivable pixels outside it do not count).

    The grid samples the drivable mask at the source pixels of OpenCV's nearest-neighbour
    resize (``floor(i · W / Ws)``), so only those pixels' probabilities are compared."""
    w, h = perception.size
    ws, hs = max(1, round(w * scale)), max(1, round(h * scale))
    x0, y0, x1, y1 = box if box is not None else (0, 0, ws, hs)
    cols = _nearest_sources(w, ws, x0, x1)
    rows = _nearest_sources(h, hs, y0, y1)
    p = perception.probs[:, rows][:, :, cols]
    off_road = (p[0] + p[1] <= p[2]).view(np.uint8)
    return cv2.distanceTransform(off_road, cv2.DIST_L2, 3), scale


def _nearest_sources(n: int, m: int, lo: int = 0, hi: int | None = None) -> slice | np.ndarray:
    """Source indices of OpenCV's nearest-neighbour resize from n to m samples, ``floor(i·n/m)``,
    of the samples lo … hi − 1 (a slice when they are evenly strided, as for an integer factor)."""
    hi = m if hi is None else hi
    idx = np.minimum(np.floor(np.arange(lo, hi) * (n / m)).astype(int), n - 1)
    step = n // m if m > 0 else 1
    if step >= 1 and np.array_equal(idx, np.arange(lo, hi) * step):
        return slice(lo * step, step * (hi - 1) + 1, step)
    return idx
