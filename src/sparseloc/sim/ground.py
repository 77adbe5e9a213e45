"""Top-down rasters of a world's ground, built once per world and sampled per pixel by the renderer.

Level 0 covers the world's bounds at ``resolution`` m/px: asphalt, sidewalks, parking, grass (each
with its own texture), asphalt patches and tyre tracks, painted markings (solid, dashed, double,
stop lines, zebra crossings, parking bays; faded and broken by their ``wear``), curbs (a light
grey strip and a thin dark line on the road side) and the shadows of boxes and trees for a
default sun. Channels are RGB plus A = shadow (0 lit … 255 full shadow), so that the renderer can
scale the shadows by the frame's light.

Coarser levels (each half the previous, by ``cv2.pyrDown``: blurred before decimation, so far
ground is smooth instead of aliased) are stacked beside level 0 in one atlas, so the renderer
samples any level with one ``cv2.remap``. A second, coarse raster holds the terrain height, its
gradient and a (dilated) road-lanelet mask.

Raster convention: pixel (row i, column j) of level 0 has its centre at world
``(x0 + j·r, y0 + i·r)``; level l pixel k has its centre at level-0 coordinate ``2^l · k``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import cv2
import numpy as np

from ..maps import HdMap
from .shapes import (
    arc_length,
    dedupe,
    lanelet_bounds,
    lanelet_polygon,
    matched_bounds,
    ribbon,
    shadow_polygon_box,
    sub_polyline,
    tree_shadow_polygons,
    vertex_normals,
)
from .world import Curb, Marking, World

# ---------------------------------------------------------------------------------------------
# materials

MATERIALS = ("ground", "road", "patch_dark", "patch_light", "sidewalk", "parking", "grass")
_MAT = {name: i for i, name in enumerate(MATERIALS)}
GROUND_KINDS = ("road", "sidewalk", "parking", "grass", "crosswalk", "parking_bay")
# RGB albedo (0..255) and texture amplitudes (fine grain, coarse blotches, paving joints).
_PALETTE = np.array([[112, 122, 84], [96, 96, 98], [80, 80, 83], [114, 113, 111],
                     [170, 166, 158], [106, 104, 102], [92, 128, 66]], dtype=np.float32)
_AMP_FINE = np.array([0.09, 0.07, 0.06, 0.06, 0.05, 0.07, 0.12], dtype=np.float32)
_AMP_COARSE = np.array([0.10, 0.05, 0.04, 0.04, 0.05, 0.06, 0.11], dtype=np.float32)
_AMP_JOINT = np.array([0.0, 0.0, 0.0, 0.0, 0.10, 0.0, 0.0], dtype=np.float32)
PAINT_COLORS = {"white": (232, 232, 226), "yellow": (226, 182, 52)}
CURB_TOP = (186, 184, 178)
CURB_EDGE = (44, 44, 44)
# Default sun for baked shadows: unit vector toward the sun (elevation 55°, azimuth 200°).
DEFAULT_SUN_ELEVATION = np.radians(55.0)
DEFAULT_SUN_AZIMUTH = np.radians(200.0)

_SHIFT = 3               # fixed-point bits of cv2 polygon coordinates (1/8 px)
_TILE = 1024             # px per drawing tile (noise textures repeat with this period)
_MAX_LEVEL0 = 20000      # px per side of level 0 (cv2.remap needs the atlas < 32767 px)


def sun_vector(elevation: float, azimuth: float) -> np.ndarray:
    """(3,) unit vector toward the sun; azimuth from world x toward y."""
    ce = np.cos(elevation)
    return np.array([ce * np.cos(azimuth), ce * np.sin(azimuth), np.sin(elevation)])


DEFAULT_SUN = sun_vector(DEFAULT_SUN_ELEVATION, DEFAULT_SUN_AZIMUTH)


@dataclass(frozen=True)
class Grid:
    """A regular top-down grid: pixel (i, j) centre at world ``(x0 + j·res, y0 + i·res)``."""

    x0: float
    y0: float
    resolution: float
    rows: int
    cols: int

    def to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """(N,2) float pixel coordinates (column, row) of world points (N,2)."""
        return (np.asarray(xy, dtype=float) - (self.x0, self.y0)) / self.resolution

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the pixel centres."""
        r = self.resolution
        return self.x0, self.y0, self.x0 + (self.cols - 1) * r, self.y0 + (self.rows - 1) * r


@dataclass(frozen=True)
class GroundRasters:
    """Everything the renderer samples from the ground.

    Attributes:
        grid: level-0 grid of the colour atlas.
        atlas: (Ha,Wa,4) uint8: RGB colour and A = baked shadow, all mip levels.
        levels: (L,4) float32 per level: x offset, y offset, width, height in the atlas (px).
        terrain_grid: grid of ``terrain`` and ``road``.
        terrain: (h,w,3) float32: height (m), dz/dx, dz/dy.
        road: (h,w) uint8: 1 inside a road lanelet or within ~1 m of one, else 0.
        flat: the terrain is one constant height (no hills): ``base``.
        base: that height.
        sun: (3,) unit vector toward the sun the shadows were baked for.
    """

    grid: Grid
    atlas: np.ndarray
    levels: np.ndarray
    terrain_grid: Grid
    terrain: np.ndarray
    road: np.ndarray
    flat: bool
    base: float
    sun: np.ndarray

    @property
    def nbytes(self) -> int:
        return int(self.atlas.nbytes + self.terrain.nbytes + self.road.nbytes)


# ---------------------------------------------------------------------------------------------
# scene items (world-space polygons with a value, drawn into tiles)


@dataclass
class _Layer:
    """Polygons (world xy) with one value each, and their bounding boxes (N,4) for culling."""

    polys: list
    values: list
    boxes: np.ndarray | None = None

    def add(self, poly: np.ndarray | None, value) -> None:
        if poly is not None and len(poly) >= 3 and np.all(np.isfinite(poly)):
            self.polys.append(np.asarray(poly, dtype=float)[:, :2])
            self.values.append(value)

    def finish(self) -> "_Layer":
        self.boxes = (np.array([[p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()]
                                for p in self.polys]) if self.polys else np.zeros((0, 4)))
        return self

    def inside(self, box: tuple[float, float, float, float]) -> np.ndarray:
        """Indices of the polygons whose bounding box meets ``box`` (xmin, ymin, xmax, ymax)."""
        b = self.boxes
        if b is None or not len(b):
            return np.zeros(0, dtype=int)
        return np.flatnonzero((b[:, 0] <= box[2]) & (b[:, 2] >= box[0])
                              & (b[:, 1] <= box[3]) & (b[:, 3] >= box[1]))


def _dash_intervals(length: float, pattern: str, dash: tuple[float, float]) -> list[tuple[float, float]]:
    if pattern != "dashed":
        return [(0.0, length)]
    p, g = max(float(dash[0]), 0.05), max(float(dash[1]), 0.0)
    starts = np.arange(0.0, length, p + g)
    return [(a, min(a + p, length)) for a in starts if min(a + p, length) - a > 0.02]


def _subtract(intervals, holes):
    out = []
    for a, b in intervals:
        pieces = [(a, b)]
        for ha, hb in holes:
            nxt = []
            for pa, pb in pieces:
                if hb <= pa or ha >= pb:
                    nxt.append((pa, pb))
                    continue
                if ha > pa:
                    nxt.append((pa, ha))
                if hb < pb:
                    nxt.append((hb, pb))
            pieces = nxt
        out += [(pa, pb) for pa, pb in pieces if pb - pa > 0.05]
    return out


def marking_polygons(m: Marking, rng: np.random.Generator) -> list[tuple[np.ndarray, tuple, float]]:
    """Paint of one marking: [(polygon (K,2), RGB, alpha)], dashes cut and worn by ``wear``."""
    P = dedupe(np.asarray(m.points, dtype=float)[:, :2])
    if len(P) < 2:
        return []
    s = arc_length(P)
    L = float(s[-1])
    w = float(m.width)
    wear = float(np.clip(m.wear, 0.0, 1.0))
    parts = {"solid": ["solid"], "dashed": ["dashed"], "stop": ["solid"],
             "solid_solid": ["solid", "solid"], "solid_dashed": ["solid", "dashed"],
             "dashed_solid": ["dashed", "solid"], "dashed_dashed": ["dashed", "dashed"]}
    if m.pattern not in parts:
        raise ValueError(f"marking pattern {m.pattern!r} is not one of {sorted(parts)}")
    if m.color not in PAINT_COLORS:
        raise ValueError(f"marking colour {m.color!r} is not one of {sorted(PAINT_COLORS)}")
    sub = parts[m.pattern]
    offsets = [0.0] if len(sub) == 1 else [(w + 0.12) / 2.0, -(w + 0.12) / 2.0]   # left, right
    color = PAINT_COLORS[m.color]
    alpha = 1.0 - 0.65 * wear
    out = []
    for pat, off in zip(sub, offsets):
        pieces = _dash_intervals(L, pat, m.dash)
        if wear > 0:
            n_holes = rng.poisson(wear * L / 5.0)
            c = rng.uniform(0, L, n_holes)
            h = rng.uniform(0.15, 1.2, n_holes) * (0.5 + wear)
            pieces = _subtract(pieces, sorted(zip(c - h / 2, c + h / 2)))
        for a, b in pieces:
            poly = ribbon(sub_polyline(P, s, a, b), off, w)
            if poly is not None:
                out.append((poly, color, alpha * float(rng.uniform(0.85, 1.0))))
    return out


def crosswalk_stripes(polygon: np.ndarray, rng: np.random.Generator) -> list[np.ndarray]:
    """Zebra bars inside a crosswalk: 0.5 m bars every 1 m across the street, each as long as the
    crossing is deep (along the traffic)."""
    (cx, cy), (a, b), ang = cv2.minAreaRect(np.asarray(polygon, dtype=np.float32)[:, :2])
    t = np.radians(ang)
    ea = np.array([np.cos(t), np.sin(t)])      # axis of side a
    eb = np.array([-np.sin(t), np.cos(t)])
    if a < b:
        a, b, ea, eb = b, a, eb, ea             # a, ea: long axis (across the street)
    c = np.array([cx, cy])
    n = int(np.floor((a - 0.5) / 1.0))
    if n <= 0 or b < 0.6:
        return []
    first = -(n - 1) / 2.0
    bars = []
    for k in range(n):
        if rng.random() < 0.03:
            continue
        m = c + ea * (first + k) * 1.0
        hu, hv = 0.25, b / 2.0 - 0.15
        bars.append(np.stack([m - ea * hu - eb * hv, m + ea * hu - eb * hv,
                              m + ea * hu + eb * hv, m - ea * hu + eb * hv]))
    return bars


def curb_road_side(curb: Curb, hd: HdMap, paved_at) -> int:
    """+1 when the road lies left of the curb's direction, -1 right, 0 unknown.

    From the map when a road lanelet has the curb's line as a bound, else from ``paved_at``,
    a function (N,2) → (N,) of paved (road/parking) ground.
    """
    P = dedupe(np.asarray(curb.points, dtype=float)[:, :2])
    if len(P) < 2:
        return 0
    if curb.line_id in hd.lines:
        L = hd.lines[curb.line_id].points[:, :2]
        same = float((P[-1] - P[0]) @ (L[-1] - L[0])) >= 0
        for ll in hd.road_lanelets:
            if ll.right == curb.line_id:     # road left of the right bound (in lanelet direction)
                side = -1 if ll.right_inverted else 1
            elif ll.left == curb.line_id:
                side = 1 if ll.left_inverted else -1
            else:
                continue
            return side if same else -side
    n = vertex_normals(P)
    a = paved_at(P + 0.8 * n).mean()
    b = paved_at(P - 0.8 * n).mean()
    if abs(a - b) < 0.2:
        return 0
    return 1 if a > b else -1


def _point_in_polygon(poly: np.ndarray, p: np.ndarray) -> float:
    return cv2.pointPolygonTest(poly.astype(np.float32).reshape(-1, 1, 2),
                                (float(p[0]), float(p[1])), True)


def _road_patches(poly: np.ndarray, rng: np.random.Generator) -> list[tuple[np.ndarray, int]]:
    """Random rectangular asphalt repairs fully inside a road polygon: [(polygon, material)]."""
    area = abs(float(cv2.contourArea(poly.astype(np.float32))))
    n = rng.poisson(area / 350.0)
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    out = []
    for _ in range(min(n, 200)):
        L, W = rng.uniform(1.0, 5.0), rng.uniform(0.6, 2.5)
        c = rng.uniform(lo, hi)
        if _point_in_polygon(poly, c) < 0.55 * np.hypot(L, W):
            continue
        t = rng.uniform(0, np.pi)
        u, v = np.array([np.cos(t), np.sin(t)]), np.array([-np.sin(t), np.cos(t)])
        rect = np.stack([c - u * L / 2 - v * W / 2, c + u * L / 2 - v * W / 2,
                         c + u * L / 2 + v * W / 2, c - u * L / 2 + v * W / 2])
        out.append((rect, _MAT["patch_dark"] if rng.random() < 0.6 else _MAT["patch_light"]))
    return out


@dataclass
class _Scene:
    material: _Layer   # value: material id (drawn in order, later over earlier)
    grime: _Layer      # value: darkening 0..255
    paint: _Layer      # value: (R, G, B, alpha 0..1)
    shadow: _Layer     # value: strength 0..255


def _scene_items(world: World, rng: np.random.Generator, sun: np.ndarray, paved_at) -> _Scene:
    material, grime, paint, shadow = _Layer([], []), _Layer([], []), _Layer([], []), _Layer([], [])
    for g in world.ground:
        if g.kind not in GROUND_KINDS:
            raise ValueError(f"ground polygon kind {g.kind!r} is not one of {GROUND_KINDS}")
        poly = dedupe(np.asarray(g.polygon, dtype=float)[:, :2])
        if len(poly) < 3:
            continue
        if g.kind in ("road", "crosswalk"):
            material.add(poly, _MAT["road"])
            if g.kind == "road":
                for rect, mat in _road_patches(poly, rng):
                    material.add(rect, mat)
            else:
                wear = float(rng.uniform(0.0, 0.4))
                for bar in crosswalk_stripes(poly, rng):
                    paint.add(bar, (*PAINT_COLORS["white"], 1.0 - 0.6 * wear))
        elif g.kind == "parking_bay":
            (_, _), (a, b), _ = cv2.minAreaRect(poly.astype(np.float32))
            if min(a, b) < 0.4:   # the polygon is the painted line itself
                paint.add(poly, (*PAINT_COLORS["white"], float(rng.uniform(0.55, 0.9))))
            else:                 # the polygon is the bay: paint its outline
                closed = np.concatenate([poly, poly[:1]])
                for k in range(len(poly)):
                    paint.add(ribbon(closed[k:k + 2], 0.0, 0.12),
                              (*PAINT_COLORS["white"], float(rng.uniform(0.55, 0.9))))
        else:
            material.add(poly, _MAT[g.kind])
    # tyre tracks and the oily centre strip of every road lanelet
    for ll in world.map.road_lanelets:
        left, right = lanelet_bounds(world.map, ll)
        Lb, Rb = matched_bounds(left, right)
        C = 0.5 * (Lb + Rb)
        if len(dedupe(C)) < 2:
            continue
        virtual = not (world.map.lines[ll.left].visible or world.map.lines[ll.right].visible)
        k = 0.5 if virtual else 1.0
        width = float(np.median(np.linalg.norm(Lb - Rb, axis=1)))
        if width > 2.4:
            for off in (-0.8, 0.8):
                grime.add(ribbon(C, off, 0.5), 255 * k * rng.uniform(0.15, 0.35))
        grime.add(ribbon(C, 0.0, 0.45), 255 * k * rng.uniform(0.1, 0.25))
    for m in world.markings:
        for poly, color, alpha in marking_polygons(m, rng):
            paint.add(poly, (*color, alpha))
    for curb in world.curbs:
        P = dedupe(np.asarray(curb.points, dtype=float)[:, :2])
        if len(P) < 2:
            continue
        side = curb_road_side(curb, world.map, paved_at)
        if side == 0:
            paint.add(ribbon(P, 0.0, 0.2), (*CURB_TOP, 1.0))
            continue
        paint.add(ribbon(P, -side * 0.11, 0.2), (*CURB_TOP, 1.0))
        paint.add(ribbon(P, side * 0.025, 0.06), (*CURB_EDGE, 0.85))
    for b in world.boxes:
        c = b.corners()
        gz = float(world.terrain.height(b.center[0], b.center[1]))
        strength = {"building": 235, "car": 215}.get(b.kind, 190)
        shadow.add(shadow_polygon_box(c, gz, sun), strength)
        if b.kind == "car":   # contact shadow right under the car
            shadow.add(c[:4, :2] + 0.08 * (c[:4, :2] - b.center[:2]), 255)
    for t in world.trees:
        crown, trunk = tree_shadow_polygons(t, sun)
        shadow.add(crown, 170)
        shadow.add(trunk, 200)
    return _Scene(material.finish(), grime.finish(), paint.finish(), shadow.finish())


# ---------------------------------------------------------------------------------------------
# textures and tiles


def _wrap_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur with periodic borders (pad by wrapping, blur, crop)."""
    p = int(np.ceil(3 * sigma)) + 1
    big = np.pad(img, p, mode="wrap")
    return cv2.GaussianBlur(big, (0, 0), sigma)[p:-p, p:-p]


def periodic_noise(rng: np.random.Generator, size: int, sigma_px: float) -> np.ndarray:
    """(size,size) float32 Gaussian-filtered white noise with period ``size``, unit std.

    Wide filters run on a grid coarser by ~sigma/2 and are upsampled (periodically), so the cost
    does not grow with the blur.
    """
    ds = 1
    while sigma_px / (2 * ds) >= 2 and size % (2 * ds) == 0 and size // (2 * ds) >= 16:
        ds *= 2
    n = size // ds
    field = rng.standard_normal((n, n)).astype(np.float32)
    if sigma_px > 0:
        field = _wrap_blur(field, sigma_px / ds)
    if ds > 1:
        p = 2
        big = np.pad(field, p, mode="wrap")
        up = cv2.resize(big, ((n + 2 * p) * ds, (n + 2 * p) * ds), interpolation=cv2.INTER_CUBIC)
        field = up[p * ds:p * ds + size, p * ds:p * ds + size]
    field = field - field.mean()
    return (field / max(float(field.std()), 1e-9)).astype(np.float32)


def _to_tile_px(poly: np.ndarray, origin: np.ndarray, res: float) -> np.ndarray:
    return np.round((poly - origin) / res * (1 << _SHIFT)).astype(np.int32)


def _draw(canvas: np.ndarray, layer: _Layer, box, origin: np.ndarray, res: float, value_fn,
          line_type: int) -> bool:
    idx = layer.inside(box)
    for i in idx:
        cv2.fillPoly(canvas, [_to_tile_px(layer.polys[i], origin, res)], value_fn(layer.values[i]),
                     line_type, _SHIFT)
    return len(idx) > 0


@dataclass(frozen=True)
class _Textures:
    fine: np.ndarray      # (T,T) float32
    coarse: np.ndarray
    speckle: np.ndarray
    joints: np.ndarray | None   # (T,T) float32 0/1 paving joints, or None


def _textures(rng: np.random.Generator, res: float) -> _Textures:
    T = _TILE
    fine = periodic_noise(rng, T, 0.6)
    coarse = (0.6 * periodic_noise(rng, T, 1.5 / res) + 0.8 * periodic_noise(rng, T, 8.0 / res))
    coarse /= coarse.std()
    speckle = periodic_noise(rng, T, 0.8)
    period = int(round(0.6 / res))
    joints = None
    if period >= 4:
        k = np.arange(T)
        line = (k % period == 0).astype(np.float32)
        joints = np.maximum(line[:, None], line[None, :])
    return _Textures(fine, coarse.astype(np.float32), speckle, joints)


def _render_tile(scene: _Scene, tex: _Textures, origin: np.ndarray, shape: tuple[int, int],
                 res: float) -> np.ndarray:
    """(h,w,4) uint8 RGBA of one tile whose pixel (0,0) centre is at world ``origin``."""
    h, w = shape
    box = (origin[0] - res, origin[1] - res, origin[0] + w * res, origin[1] + h * res)
    mat = np.zeros((h, w), np.uint8)
    _draw(mat, scene.material, box, origin, res, lambda v: int(v), cv2.LINE_8)
    grime = np.zeros((h, w), np.uint8)
    has_grime = _draw(grime, scene.grime, box, origin, res, lambda v: float(v), cv2.LINE_AA)
    pre = np.zeros((h, w, 3), np.uint8)
    alpha = np.zeros((h, w), np.uint8)
    idx = scene.paint.inside(box)
    for i in idx:
        r, g, b, a = scene.paint.values[i]
        pts = [_to_tile_px(scene.paint.polys[i], origin, res)]
        cv2.fillPoly(pre, pts, (r * a, g * a, b * a), cv2.LINE_AA, _SHIFT)
        cv2.fillPoly(alpha, pts, 255.0 * a, cv2.LINE_AA, _SHIFT)
    m = 8   # shadow margin for the blur
    shadow = np.zeros((h + 2 * m, w + 2 * m), np.uint8)
    sbox = (box[0] - m * res, box[1] - m * res, box[2] + m * res, box[3] + m * res)
    if _draw(shadow, scene.shadow, sbox, origin - m * res, res, lambda v: float(v), cv2.LINE_AA):
        shadow = cv2.GaussianBlur(shadow, (0, 0), max(0.12 / res, 0.6))
    shadow = shadow[m:m + h, m:m + w]

    col = _PALETTE[mat]                                                # (h,w,3)
    t = 1.0 + _AMP_FINE[mat] * tex.fine[:h, :w] + _AMP_COARSE[mat] * tex.coarse[:h, :w]
    if tex.joints is not None:
        t *= 1.0 - _AMP_JOINT[mat] * tex.joints[:h, :w]
    if has_grime:
        t *= 1.0 - grime.astype(np.float32) * (0.35 / 255.0)
    col *= t[..., None]
    if len(idx):
        k = np.clip(0.94 + 0.1 * tex.speckle[:h, :w], 0.0, 1.0)   # mild speckle; wear breaks paint
        a = alpha.astype(np.float32) * (1.0 / 255.0) * k
        col *= (1.0 - a)[..., None]
        col += pre.astype(np.float32) * k[..., None]
    out = np.empty((h, w, 4), np.uint8)
    np.clip(col + 0.5, 0, 255, out=col)
    out[..., :3] = col
    out[..., 3] = shadow
    return out


# ---------------------------------------------------------------------------------------------
# the rasters


def world_extent(world: World, margin: float = 5.0) -> tuple[float, float, float, float]:
    """(xmin, ymin, xmax, ymax) covering the world's bounds, ground, paint and map, plus margin."""
    pts = [np.asarray(g.polygon, dtype=float)[:, :2] for g in world.ground]
    pts += [np.asarray(m.points, dtype=float)[:, :2] for m in world.markings]
    pts += [ls.points[:, :2] for ls in world.map.lines.values()]
    xmin, ymin, xmax, ymax = world.bounds
    if xmax > xmin and ymax > ymin:
        pts.append(np.array([[xmin, ymin], [xmax, ymax]]))
    if not pts:
        raise ValueError("world has no bounds, ground, markings or map lines to raster")
    P = np.concatenate(pts)
    if not np.all(np.isfinite(P)):
        raise ValueError("world geometry is not finite")
    lo, hi = P.min(axis=0) - margin, P.max(axis=0) + margin
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def _terrain_raster(world: World, extent, step: float) -> tuple[Grid, np.ndarray, np.ndarray, np.ndarray]:
    """Terrain grid, (h,w,3) float32 height/gradient, (h,w) uint8 road and paved masks."""
    x0, y0, x1, y1 = extent
    cols = int(np.ceil((x1 - x0) / step)) + 1
    rows = int(np.ceil((y1 - y0) / step)) + 1
    grid = Grid(x0, y0, step, rows, cols)
    out = np.zeros((rows, cols, 3), np.float32)
    xs = x0 + step * np.arange(cols)
    for i0 in range(0, rows, 256):        # in row blocks: float64 temporaries stay small
        X, Y = np.meshgrid(xs, y0 + step * np.arange(i0, min(i0 + 256, rows)))
        out[i0:i0 + 256, :, 0] = world.terrain.height(X, Y)
        gx, gy = world.terrain.gradient(X, Y)
        out[i0:i0 + 256, :, 1] = gx
        out[i0:i0 + 256, :, 2] = gy
    road = np.zeros((rows, cols), np.uint8)
    origin = np.array([x0, y0])
    for ll in world.map.road_lanelets:
        poly = lanelet_polygon(world.map, ll)[:, :2]
        cv2.fillPoly(road, [_to_tile_px(poly, origin, step)], 1, cv2.LINE_8, _SHIFT)
    k = 2 * int(np.ceil(1.0 / step)) + 1
    road_near = cv2.dilate(road, np.ones((k, k), np.uint8))
    paved = np.zeros((rows, cols), np.uint8)
    for g in world.ground:
        if g.kind in ("road", "parking", "crosswalk"):
            cv2.fillPoly(paved, [_to_tile_px(np.asarray(g.polygon, float)[:, :2], origin, step)], 1,
                         cv2.LINE_8, _SHIFT)
    paved |= road
    return grid, out, road_near, paved


def build_ground_rasters(world: World, resolution: float = 0.1, seed: int = 0,
                         sun: np.ndarray | None = None) -> GroundRasters:
    """Build the colour atlas and terrain raster of a world (deterministic for ``seed``).

    Args:
        world: the world.
        resolution: level-0 metres per pixel; raised (with a warning) when the world would need
            more than 20000 px per side.
        seed: seed of textures, patches, wear and paint breaks.
        sun: (3,) unit vector toward the sun for the baked shadows; default :data:`DEFAULT_SUN`.
    """
    if not (np.isfinite(resolution) and resolution > 0):
        raise ValueError(f"ground resolution must be positive, got {resolution}")
    sun = DEFAULT_SUN if sun is None else np.asarray(sun, dtype=float) / np.linalg.norm(sun)
    if sun[2] <= 0:
        raise ValueError("the sun for baked shadows must be above the horizon")
    extent = world_extent(world)
    span = max(extent[2] - extent[0], extent[3] - extent[1])
    if span / resolution + 1 > _MAX_LEVEL0:
        new = span / (_MAX_LEVEL0 - 1)
        warnings.warn(f"world spans {span:.0f} m: ground resolution raised from {resolution} to "
                      f"{new:.3f} m/px", stacklevel=2)
        resolution = new
    rng = np.random.default_rng([seed, 0x67726F])
    tgrid, terrain, road, paved = _terrain_raster(world, extent, max(0.5, 2.0 * resolution))

    def paved_at(xy: np.ndarray) -> np.ndarray:
        q = np.round(tgrid.to_pixel(xy)).astype(int)
        ok = (q[:, 0] >= 0) & (q[:, 0] < tgrid.cols) & (q[:, 1] >= 0) & (q[:, 1] < tgrid.rows)
        v = np.zeros(len(q))
        v[ok] = paved[q[ok, 1], q[ok, 0]]
        return v

    scene = _scene_items(world, rng, sun, paved_at)
    tex = _textures(rng, resolution)
    x0, y0 = extent[0], extent[1]
    cols = int(np.ceil((extent[2] - x0) / resolution)) + 1
    rows = int(np.ceil((extent[3] - y0) / resolution)) + 1
    grid = Grid(x0, y0, resolution, rows, cols)

    sizes = [(rows, cols)]
    while len(sizes) < 9 and min(sizes[-1]) > 16:
        r, c = sizes[-1]
        sizes.append(((r + 1) // 2, (c + 1) // 2))
    boxes = [(0, 0, cols, rows)]
    y = 0
    for r, c in sizes[1:]:
        boxes.append((cols + 2, y, c, r))
        y += r + 2
    atlas = np.zeros((max(rows, y), cols + 2 + (sizes[1][1] if len(sizes) > 1 else 0), 4), np.uint8)
    for i0 in range(0, rows, _TILE):
        for j0 in range(0, cols, _TILE):
            h, w = min(_TILE, rows - i0), min(_TILE, cols - j0)
            origin = np.array([x0 + j0 * resolution, y0 + i0 * resolution])
            atlas[i0:i0 + h, j0:j0 + w] = _render_tile(scene, tex, origin, (h, w), resolution)
    for (ox, oy, w, h), (pox, poy, pw, ph) in zip(boxes[1:], boxes[:-1]):
        cv2.pyrDown(atlas[poy:poy + ph, pox:pox + pw], dst=atlas[oy:oy + h, ox:ox + w], dstsize=(w, h))
    flat = len(world.terrain.waves) == 0 and world.terrain.grid is None
    return GroundRasters(grid=grid, atlas=atlas, levels=np.array(boxes, dtype=np.float32),
                         terrain_grid=tgrid, terrain=terrain, road=road, flat=flat,
                         base=float(world.terrain.base), sun=sun)
