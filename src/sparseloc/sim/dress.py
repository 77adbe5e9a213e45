"""Dress an existing Lanelet2 map (a real city's) as a world the renderer can draw.

Markings come from the line types, curbs from curbstones, lights from the map's traffic lights
(with poles or mast arms added under them), road surface from the road lanelets, sidewalks
outside curbs and road borders; buildings and trees fill the free space away from the roads. The
terrain is a height grid fitted to the map's own points, so the painted lines lie where the map
says they are.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.interpolate import griddata
from scipy.spatial import cKDTree

from ..maps import HdMap
from .world import Box3d, Curb, GroundPolygon, Marking, Terrain, Tree, World


PATTERNS = ("solid", "dashed", "solid_solid", "solid_dashed", "dashed_solid", "dashed_dashed")


def lanelet_polygon(hd: HdMap, lanelet_id: int) -> np.ndarray:
    """(M,2) outline of a lanelet: its left bound, then its right bound backwards."""
    ll = hd.lanelets[lanelet_id]
    L = hd.lines[ll.left].points[:, :2]
    R = hd.lines[ll.right].points[:, :2]
    L = L[::-1] if ll.left_inverted else L
    R = R[::-1] if ll.right_inverted else R
    return np.concatenate([L, R[::-1]])


def fit_terrain(hd: HdMap, step: float = 2.0, margin: float = 60.0) -> Terrain:
    """Height grid through every map point (linear inside their hull, nearest outside)."""
    P = np.concatenate([ls.points for ls in hd.lines.values()])
    lo = P[:, :2].min(axis=0) - margin
    hi = P[:, :2].max(axis=0) + margin
    xs = np.arange(lo[0], hi[0] + step, step)
    ys = np.arange(lo[1], hi[1] + step, step)
    gx, gy = np.meshgrid(xs, ys)
    if np.ptp(P[:, 2]) < 1e-6 or len(P) < 4:
        grid = np.full(gx.shape, float(np.median(P[:, 2])))
    else:
        # thin the points to one per grid cell so griddata stays fast on large maps
        key = np.floor((P[:, :2] - lo) / step).astype(np.int64)
        _, first = np.unique(key[:, 0] * 1_000_003 + key[:, 1], return_index=True)
        Q = P[first]
        try:
            grid = griddata(Q[:, :2], Q[:, 2], (gx, gy), method="linear")
        except Exception:  # degenerate (collinear) point sets
            grid = np.full(gx.shape, np.nan)
        near = griddata(Q[:, :2], Q[:, 2], (gx, gy), method="nearest")
        grid = np.where(np.isfinite(grid), grid, near)
    return Terrain(0.0, np.zeros((0, 4)), grid=grid, grid_origin=(float(lo[0]), float(lo[1])),
                   grid_step=step)


def dress_map(hd: HdMap, seed: int = 0, name: str = "map") -> World:
    """A :class:`World` around a real map; deterministic for a seed. The map is not changed."""
    rng = np.random.default_rng(seed)
    terrain = fit_terrain(hd)
    road_ids = [ll.id for ll in hd.road_lanelets]
    P = np.concatenate([ls.points for ls in hd.lines.values()])
    lo, hi = P[:, :2].min(axis=0) - 40, P[:, :2].max(axis=0) + 40
    ground = [GroundPolygon("grass", np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]]))]
    markings, curbs = [], []
    base_wear = rng.uniform(0.0, 0.4)

    border_ids = {b for i in road_ids for b in (hd.lanelets[i].left, hd.lanelets[i].right)}
    # a road raster (1 m cells) tells which side of a curb or road border is off the road
    res = 1.0
    W = int(np.ceil((hi[0] - lo[0]) / res)) + 1
    H = int(np.ceil((hi[1] - lo[1]) / res)) + 1
    road = np.zeros((H, W), np.uint8)
    to_px = lambda xy: np.round((xy - lo) / res).astype(np.int32)  # noqa: E731
    for i in road_ids:
        cv2.fillPoly(road, [to_px(lanelet_polygon(hd, i))], 1)
    for lid in sorted(border_ids):
        ls = hd.lines[lid]
        xy = ls.points[:, :2]
        if ls.type not in ("curbstone", "road_border") or len(xy) < 2:
            continue
        d = np.gradient(xy, axis=0)
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
        n = np.stack([-d[:, 1], d[:, 0]], axis=1)
        for side in (1.0, -1.0):
            probe = np.clip(to_px(xy + side * 1.5 * n), 0, [W - 1, H - 1])
            if road[probe[:, 1], probe[:, 0]].mean() < 0.3:
                ground.append(GroundPolygon("sidewalk", np.concatenate([xy, (xy + side * 3.0 * n)[::-1]])))
    for i in road_ids:
        ground.append(GroundPolygon("road", lanelet_polygon(hd, i)))
    for ll in hd.lanelets.values():
        if ll.subtype == "crosswalk":
            ground.append(GroundPolygon("crosswalk", lanelet_polygon(hd, ll.id)))
    for ls in hd.lines.values():
        wear = float(np.clip(base_wear + rng.normal(0, 0.15), 0, 0.9))
        if ls.type in ("line_thin", "line_thick"):
            pattern = ls.subtype if ls.subtype in PATTERNS else "solid"   # e.g. a map's "unknown"
            color = "yellow" if ls.attributes.get("color") == "yellow" else "white"
            markings.append(Marking(ls.points[:, :2].copy(), 0.12 if ls.type == "line_thin" else 0.25,
                                    pattern, color, wear, (3.0, 6.0), ls.id))
        elif ls.type == "stop_line":
            markings.append(Marking(ls.points[:, :2].copy(), 0.3, "stop", "white", wear, (3.0, 6.0), ls.id))
        elif ls.type == "curbstone":
            curbs.append(Curb(ls.points[:, :2].copy(), 0.05 if ls.subtype == "low" else 0.12, ls.id))

    boxes: list[Box3d] = []
    edge_pts = np.concatenate([hd.lines[b].points[:, :2] for b in border_ids
                               if hd.lines[b].type in ("curbstone", "road_border")] or [np.zeros((0, 2))])
    edge_tree = cKDTree(edge_pts) if len(edge_pts) else None
    for t in hd.traffic_lights.values():
        c = t.center
        g = float(terrain.height(c[0], c[1]))
        px = to_px(c[:2])
        over_road = 0 <= px[0] < W and 0 <= px[1] < H and road[px[1], px[0]] > 0
        foot = c[:2] - 0.25 * t.facing[:2]
        if over_road and edge_tree is not None:
            dist, k = edge_tree.query(c[:2])
            if dist < 20:
                foot = edge_pts[k] + (edge_pts[k] - c[:2]) / max(dist, 1e-6) * 1.0
                mid = (foot + c[:2]) / 2
                L = float(np.linalg.norm(c[:2] - foot))
                ang = float(np.arctan2(c[1] - foot[1], c[0] - foot[0]))
                boxes.append(Box3d(np.array([mid[0], mid[1], c[2] + t.height / 2 + 0.2]),
                                   np.array([L, 0.15, 0.15]), ang, (70, 72, 75), "arm"))
        top = c[2] + t.height / 2 + 0.3 - g
        boxes.append(Box3d(np.array([foot[0], foot[1], g + top / 2]), np.array([0.18, 0.18, top]),
                           0.0, (70, 72, 75), "pole"))

    # buildings and trees in the free space
    free = cv2.distanceTransform((1 - road).astype(np.uint8), cv2.DIST_L2, 5) * res
    trees: list[Tree] = []
    cand = np.argwhere((free > 3.5) & (free < 5.5))
    for j, i in cand[rng.permutation(len(cand))[: max(1, len(cand) // 60)]]:
        x, y = lo + np.array([i, j]) * res
        trees.append(Tree(np.array([x, y, float(terrain.height(x, y))]), rng.uniform(2.0, 3.5),
                          rng.uniform(0.12, 0.25), rng.uniform(1.5, 3.0)))
    occupied = np.zeros_like(road)
    cand = np.argwhere((free > 9.0) & (free < 14.0))
    for j, i in cand[rng.permutation(len(cand))]:
        if occupied[j, i]:
            continue
        size = rng.uniform(8, 18)
        x, y = lo + np.array([i, j]) * res
        r = int(size / res)
        if free[j, i] - size / 2 < 5.0:
            continue
        occupied[max(0, j - r):j + r, max(0, i - r):i + r] = 1
        h = rng.uniform(6, 22)
        z = float(terrain.height(x, y)) - 0.5
        grey = int(rng.integers(120, 215))
        boxes.append(Box3d(np.array([x, y, z + h / 2]), np.array([size, size * rng.uniform(0.7, 1.3), h]),
                           float(rng.uniform(0, np.pi)), (grey, grey - 5, grey - 12), "building"))
    order = {"grass": 0, "sidewalk": 1, "road": 2, "crosswalk": 3}
    ground.sort(key=lambda g: order.get(g.kind, 4))
    return World(map=hd, terrain=terrain, ground=ground, markings=markings, curbs=curbs, boxes=boxes,
                 trees=trees, bounds=(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])),
                 seed=seed, name=name)
