"""The drivable area's edges where no visible lane border runs: intersections.

The simulator's drivable-area label is the union of the road lanelets (``sim.render.labels``),
so the perception sees a border wherever that union ends. Along streets it ends on a curb or a
painted edge line the map already has; inside an intersection it ends on the outer bounds of the
connector lanelets (corners, the far side of a T, the islands between turning lanes), which
the map draws as ``virtual`` lines. A real HD map carries those edges (Lanelet2 curbstones around
the corners, Argoverse 2's drivable-area polygons); :func:`drivable_edges` finds them so that the
city generator can write them as ``road_border`` lines (:attr:`sparseloc.maps.HdMap.lane_borders`
includes such lines that bound no lanelet).

The union is rasterised at ``resolution`` (OpenCV ``fillPoly`` per lanelet, 4 bits of
sub-pixel precision), its outline traced (``findContours``, outer edges and holes), and the
outline points within ``clearance`` of a visible border dropped; runs of at least
``min_length`` remain, simplified to within ``tolerance``.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree

from ..maps import HdMap, resample_polyline
from .shapes import lanelet_polygon

_SUBPIXEL = 4   # bits of fillPoly's fixed-point coordinates


def drivable_edges(hd: HdMap, resolution: float = 0.1, clearance: float = 0.4, min_length: float = 2.0,
                   tolerance: float = 0.05) -> list[np.ndarray]:
    """(M,2) polylines (world xy, m) of the road lanelets' union outline where no visible lane
    border lies within ``clearance`` m, each at least ``min_length`` m of outline, simplified to
    ``tolerance`` m. Closed outlines (islands) come back as open runs. Empty for a map without
    road lanelets."""
    polys = [lanelet_polygon(hd, ll)[:, :2] for ll in hd.road_lanelets]
    polys = [P for P in polys if len(P) >= 3]
    if not polys:
        return []
    every = np.concatenate(polys)
    lo = every.min(axis=0) - 2.0
    size = np.ceil((every.max(axis=0) + 2.0 - lo) / resolution).astype(int)
    mask = np.zeros((size[1], size[0]), np.uint8)
    scale = (1 << _SUBPIXEL) / resolution
    for P in polys:   # one call each, as the label fills them: in one call overlaps would cancel (even-odd)
        cv2.fillPoly(mask, [np.round((P - lo) * scale - (1 << _SUBPIXEL) / 2).astype(np.int32).reshape(-1, 1, 2)],
                     255, cv2.LINE_8, _SUBPIXEL)
    # neighbouring lanelets share their bounds; closing seals the hairline gaps rasterising leaves
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    contours, _ = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    visible = [resample_polyline(ls.points, resolution)[:, :2] for ls in hd.lane_borders if len(ls.points)]
    tree = cKDTree(np.concatenate(visible)) if visible else None
    out: list[np.ndarray] = []
    for c in contours:
        P = (c[:, 0, :].astype(float) + 0.5) * resolution + lo
        free = np.ones(len(P), bool) if tree is None else tree.query(P)[0] > clearance
        if free.all():                          # a closed outline: open it where it starts
            runs = [np.arange(len(P) + 1) % len(P)]
        else:
            start = int(np.flatnonzero(~free)[0])   # roll so that no run wraps around the end
            order = (np.arange(len(P)) + start) % len(P)
            idx = np.flatnonzero(free[order])
            runs = [order[r] for r in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1) if len(r)]
        for run in runs:
            Q = P[run]
            if len(Q) < 2 or np.linalg.norm(np.diff(Q, axis=0), axis=1).sum() < min_length:
                continue
            simple = cv2.approxPolyDP(Q.astype(np.float32).reshape(-1, 1, 2), tolerance, False)[:, 0, :]
            out.append(simple.astype(float))
    return out


__all__ = ["drivable_edges"]
