"""Spatial index of a map: lane borders resampled to points in a KD-tree, visibility queries."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import math

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import PinholeCamera
from ..geometry.se3 import as_matrix
from .model import HdMap, TrafficLight


def resample_polyline(points: np.ndarray, spacing: float) -> np.ndarray:
    """Points every ``spacing`` metres along a polyline (M,3), both ends kept; returns (K,3).

    The last interval is shorter than ``spacing`` when the length is not a multiple of it.
    """
    P = np.asarray(points, dtype=float)
    if len(P) < 2:
        return P.copy()
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return P[:1].copy()
    t = np.arange(0.0, s[-1], spacing)
    if s[-1] - t[-1] > 1e-9:
        t = np.append(t, s[-1])
    return np.stack([np.interp(t, s, P[:, k]) for k in range(3)], axis=1)


def _length(P: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(P, axis=0), axis=1).sum())


def _at_fractions(P: np.ndarray, n: int) -> np.ndarray:
    """(n,D) points at equal fractions of the arc length of a polyline (M,D), ends included."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, P[:, k]) for k in range(P.shape[1])], axis=1)


@dataclass(frozen=True)
class VisibleMap:
    """What the map shows a camera at one pose.

    Attributes:
        points: (N,3) lane-border points in the world frame.
        border: (N,) index of each point's border in :attr:`MapIndex.borders`.
        uv: (N,2) their pixel positions; depth (N,) metres.
        lights: the visible traffic lights; light_uv (L,2) their projected centres.
    """

    points: np.ndarray
    border: np.ndarray
    uv: np.ndarray
    depth: np.ndarray
    lights: tuple[TrafficLight, ...]
    light_uv: np.ndarray


class MapIndex:
    """Lane-border points (every ``spacing`` m) and traffic lights of a map, in KD-trees.

    Args:
        hd: the map.
        spacing: distance between resampled border points (m).
    """

    def __init__(self, hd: HdMap, spacing: float = 0.5):
        if not spacing > 0:
            raise ValueError(f"spacing must be positive, got {spacing}")
        self.map = hd
        self.spacing = float(spacing)
        self.borders = hd.lane_borders
        pts, owner = [], []
        for i, ls in enumerate(self.borders):
            r = resample_polyline(ls.points, spacing)
            pts.append(r)
            owner.append(np.full(len(r), i, dtype=np.int32))
        self.points = np.concatenate(pts) if pts else np.zeros((0, 3))
        self.point_border = np.concatenate(owner) if owner else np.zeros(0, dtype=np.int32)
        self._tree = cKDTree(self.points[:, :2]) if len(self.points) else None
        self.lights = tuple(hd.traffic_lights.values())
        self.light_centers = (np.stack([t.center for t in self.lights]) if self.lights
                              else np.zeros((0, 3)))
        self.light_facing = (np.stack([t.facing for t in self.lights]) if self.lights
                             else np.zeros((0, 3)))
        self._light_tree = cKDTree(self.light_centers[:, :2]) if self.lights else None

    def __len__(self) -> int:
        return len(self.points)

    @cached_property
    def lane_centres(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, cKDTree | None]:
        """Centre lines of the road lanelets, built on first use: points (K,2), unit driving
        directions (K,2), half widths (K,), and a KD-tree of the points (None when K = 0).
        The points of one lanelet are consecutive, in driving order (:attr:`lane_centre_ids`)."""
        return self._lane_centres[:4]

    @property
    def lane_centre_ids(self) -> np.ndarray:
        """(K,) the lanelet (its position in ``map.road_lanelets``) of each :attr:`lane_centres` point."""
        return self._lane_centres[4]

    @cached_property
    def _lane_centres(self):
        pts, dirs, half, ids = [], [], [], []
        for i, ll in enumerate(self.map.road_lanelets):
            left = self.map.lines[ll.left].points[::-1 if ll.left_inverted else 1, :2]
            right = self.map.lines[ll.right].points[::-1 if ll.right_inverted else 1, :2]
            if len(left) < 2 or len(right) < 2:
                continue
            n = max(2, int(np.ceil(max(_length(left), _length(right)) / self.spacing)) + 1)
            a, b = _at_fractions(left, n), _at_fractions(right, n)
            c = 0.5 * (a + b)
            d = np.gradient(c, axis=0)
            norm = np.linalg.norm(d, axis=1)
            ok = norm > 1e-9
            pts.append(c[ok])
            dirs.append(d[ok] / norm[ok, None])
            half.append(0.5 * np.linalg.norm(a - b, axis=1)[ok])
            ids.append(np.full(int(ok.sum()), i, dtype=np.int64))
        P = np.concatenate(pts) if pts else np.zeros((0, 2))
        return (P, np.concatenate(dirs) if dirs else np.zeros((0, 2)),
                np.concatenate(half) if half else np.zeros(0), cKDTree(P) if len(P) else None,
                np.concatenate(ids) if ids else np.zeros(0, dtype=np.int64))

    @cached_property
    def lane_successors(self) -> tuple[tuple[int, ...], ...]:
        """For each road lanelet (its position in ``map.road_lanelets``), those that continue it:
        whose centre line starts within 1 m of where its own ends, heading within 45° of its end
        (a junction's branches are several). Lanelets without a centre line have none."""
        P, D, _, tree = self.lane_centres
        ids = self.lane_centre_ids
        n = len(self.map.road_lanelets)
        if tree is None:
            return ((),) * n
        first = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
        last = np.r_[first[1:] - 1, len(ids) - 1]
        starts = cKDTree(P[first])
        out: list[tuple[int, ...]] = [()] * n
        for a, b in zip(first, last):
            near = starts.query_ball_point(P[b], 1.0)
            out[int(ids[a])] = tuple(sorted(int(ids[first[j]]) for j in near
                                            if ids[first[j]] != ids[a] and D[first[j]] @ D[b] > math.cos(math.pi / 4)))
        return tuple(out)

    @cached_property
    def unpainted_bounds(self) -> dict[int, np.ndarray]:
        """Bounds of road lanelets that the image shows as no line (``virtual``: an
        intersection's connectors), by line id: their points (K,3) every ``spacing`` m. The
        image shows such a bound only as an edge of the drivable classes — of the "direct" area
        where the route takes that lanelet (:meth:`ways_ahead`)."""
        ids = {b for ll in self.map.road_lanelets for b in (ll.left, ll.right)}
        return {i: resample_polyline(self.map.lines[i].points, self.spacing) for i in sorted(ids)
                if not self.map.lines[i].visible and len(self.map.lines[i].points) >= 2}

    def ways_ahead(self, lane: int, depth: int = 2) -> tuple[np.ndarray, ...]:
        """The unpainted bounds along each way a car in road lanelet ``lane`` (its position in
        ``map.road_lanelets``) can take through ``depth`` more lanelets (:attr:`lane_successors`):
        one (K,3) array of :attr:`unpainted_bounds` points per distinct way, ways along painted
        lines only left out (empty tuple: none). Before a junction, one per branch."""
        cache = self.__dict__.setdefault("_ways_ahead", {})
        if (lane, depth) in cache:
            return cache[(lane, depth)]
        lanelets, bounds = self.map.road_lanelets, self.unpainted_bounds
        paths = [[lane]]
        for _ in range(depth):
            paths = [p + [b] for p in paths for b in self.lane_successors[p[-1]]] + [
                p for p in paths if not self.lane_successors[p[-1]]]
        ways, seen = [], set()
        for p in paths:
            key = tuple(sorted({b for q in p for b in (lanelets[q].left, lanelets[q].right) if b in bounds}))
            if key and key not in seen:
                seen.add(key)
                ways.append(np.concatenate([bounds[b] for b in key]))
        cache[(lane, depth)] = out = tuple(ways)
        return out

    def on_road(self, T_world_vehicle, max_offset: float = 1.0, max_angle_deg: float = 30.0) -> bool:
        """Whether the vehicle stands in a road lanelet and heads its way: some lanelet centre
        point lies within its half width + ``max_offset`` m (horizontally) of the vehicle and
        runs within ``max_angle_deg`` of the vehicle's heading (its x axis)."""
        points, dirs, half, tree = self.lane_centres
        if tree is None:
            return False
        T = as_matrix(T_world_vehicle)
        xy, heading = T[:2, 3], T[:2, 0] / max(np.linalg.norm(T[:2, 0]), 1e-12)
        idx = np.asarray(tree.query_ball_point(xy, float(half.max()) + max_offset), dtype=np.int64)
        if not len(idx):
            return False
        dist = np.linalg.norm(points[idx] - xy, axis=1)
        aligned = dirs[idx] @ heading >= np.cos(np.radians(max_angle_deg))
        return bool(np.any(aligned & (dist <= half[idx] + max_offset)))

    def lanelets_at(self, T_world_vehicle: np.ndarray, max_offset: float = 0.5,
                    max_angle_deg: float = 30.0) -> np.ndarray:
        """(H,) the road lanelet each of (H,4,4) vehicle poses stands in (its position in
        ``map.road_lanelets``; -1 for none): the lanelet of the nearest centre-line point within its
        half width + ``max_offset`` m (horizontally) that runs within ``max_angle_deg`` of the pose's
        heading — the test of :meth:`on_road`, vectorised, among the 256 centre points nearest each pose."""
        T = np.asarray(T_world_vehicle, dtype=float).reshape(-1, 4, 4)
        points, dirs, half, tree = self.lane_centres
        if tree is None:
            return np.full(len(T), -1, dtype=np.int64)
        k = min(256, len(points))          # 0.5 m apart: every point within reach of a few lanes
        d, j = tree.query(T[:, :2, 3], k=k, distance_upper_bound=float(half.max()) + max_offset)
        d, j = d.reshape(len(T), k), j.reshape(len(T), k)
        found_pt = j < len(points)
        j = np.where(found_pt, j, 0)
        heading = T[:, :2, 0] / np.maximum(np.linalg.norm(T[:, :2, 0], axis=1, keepdims=True), 1e-12)
        ok = found_pt & (np.einsum("hkc,hc->hk", dirs[j], heading) >= np.cos(np.radians(max_angle_deg))) & (
            d <= half[j] + max_offset)
        first = np.argmax(ok, axis=1)
        rows = np.arange(len(T))
        return np.where(ok[rows, first], self.lane_centre_ids[j[rows, first]], -1)

    def near(self, xy: np.ndarray, radius: float) -> np.ndarray:
        """Indices (K,) of border points within ``radius`` (horizontal) of ``xy`` (2,)."""
        if self._tree is None:
            return np.zeros(0, dtype=np.int64)
        return np.asarray(self._tree.query_ball_point(np.asarray(xy)[:2], radius,
                                                      return_sorted=False), dtype=np.int64)

    def ground_plane(self, xy: np.ndarray, radius: float = 10.0,
                     min_spread: float = 0.5) -> tuple[np.ndarray, float] | None:
        """The road plane ``n·p + d = 0`` around ``xy`` (2,): least-squares ``z = a·x + b·y + c``
        through the border points within ``radius`` (horizontal); ``n`` (3,) unit, pointing up.

        None when fewer than 3 points are near, or they do not span an area (standard deviation
        along their narrower horizontal axis below ``min_spread`` m: a single border line leaves
        the cross slope open).
        """
        idx = self.near(xy, radius)
        if len(idx) < 3:
            return None
        P = self.points[idx]
        c = P.mean(axis=0)
        q = P[:, :2] - c[:2]
        # 2×2 scatter and its smaller eigenvalue in closed form (a lstsq/eigvalsh call costs more
        # than the arithmetic here, and this runs every frame)
        (sxx, sxy), (_, syy) = (q.T @ q).tolist()
        half_tr, half_diff = 0.5 * (sxx + syy), 0.5 * (sxx - syy)
        lam_min = half_tr - math.sqrt(half_diff * half_diff + sxy * sxy)
        if math.sqrt(max(lam_min / len(q), 0.0)) < min_spread:
            return None
        # least squares z = a·x + b·y through the centred points: the normal equations, well
        # conditioned here (the spread check bounds the smaller eigenvalue)
        zx, zy = (q.T @ (P[:, 2] - c[2])).tolist()
        det = sxx * syy - sxy * sxy
        a, b = (syy * zx - sxy * zy) / det, (sxx * zy - sxy * zx) / det
        n = np.array([-a, -b, 1.0]) / math.sqrt(a * a + b * b + 1.0)
        return n, float(-n @ c)

    def visible(self, T_world_vehicle, camera: PinholeCamera, max_range: float = 50.0,
                margin: float = 0.0, light_range: float | None = None) -> VisibleMap:
        """Lane-border points and traffic lights inside the camera frustum within range.

        A point is visible when it projects inside the image (shrunk by ``margin`` px) and lies
        in front of the camera no farther than ``max_range`` (horizontal distance from the
        camera). A light is visible when its centre is, within ``light_range`` (default
        ``max_range``), and its lamps face the camera.
        """
        T_wc = camera.T_world_camera(as_matrix(T_world_vehicle))
        c = T_wc[:3, 3]
        # The frustum within range lies in a disc of radius max_range around the camera;
        # a disc centred half-way along the optical axis is tighter but needs the FOV, so keep
        # the simple and exact-enough query here.
        idx = self.near(c[:2], max_range)
        proj = camera.project(self.points[idx], T_world_vehicle, margin=margin)
        keep = proj.valid
        idx = idx[keep]
        order = np.argsort(idx, kind="stable")
        idx = idx[order]
        uv = proj.uv[keep][order]
        depth = proj.depth[keep][order]

        lights: tuple[TrafficLight, ...] = ()
        light_uv = np.zeros((0, 2))
        if self._light_tree is not None:
            li = np.asarray(self._light_tree.query_ball_point(
                c[:2], max_range if light_range is None else light_range), dtype=np.int64)
            if len(li):
                lp = camera.project(self.light_centers[li], T_world_vehicle, margin=margin)
                to_cam = c[None, :2] - self.light_centers[li, :2]
                facing_ok = np.einsum("ij,ij->i", to_cam, self.light_facing[li, :2]) > 0
                ok = lp.valid & facing_ok
                li = li[ok]
                order = np.argsort(li)
                lights = tuple(self.lights[i] for i in li[order])
                light_uv = lp.uv[ok][order]
        return VisibleMap(points=self.points[idx], border=self.point_border[idx], uv=uv,
                          depth=depth, lights=lights, light_uv=light_uv)
