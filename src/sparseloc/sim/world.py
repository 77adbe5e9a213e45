"""What a simulated world is made of: the HD map plus everything the camera sees besides it.

The generator (:mod:`sparseloc.sim.city`) and the dresser of real Lanelet2 maps produce a
:class:`World`; the renderer (:mod:`sparseloc.sim.render`) draws it. All coordinates are in the
map's local world frame (ENU, metres, z up).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..maps import HdMap


@dataclass(frozen=True)
class Terrain:
    """Ground height ``z(x, y) = base + Σ_i a_i · sin(k_i · (x, y) + φ_i) + grid(x, y)``.

    Generated cities use the waves (gentle hills); dressed real maps use the grid, a height
    field fitted to the map's own points.

    Attributes:
        base: height offset (m).
        waves: (W,4) rows ``(a_i, kx_i, ky_i, φ_i)``: amplitude (m), wave vector (rad/m), phase.
        grid: (H,W) heights (m) sampled every ``grid_step`` m from ``grid_origin`` (x, y), bilinear
            in between and clamped outside; or None.
    """

    base: float = 0.0
    waves: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    grid: np.ndarray | None = None
    grid_origin: tuple[float, float] = (0.0, 0.0)
    grid_step: float = 5.0

    def __post_init__(self) -> None:
        w = np.asarray(self.waves, dtype=float).reshape(-1, 4)
        w.setflags(write=False)
        object.__setattr__(self, "waves", w)
        if self.grid is not None:
            g = np.asarray(self.grid, dtype=float)
            if g.ndim != 2 or min(g.shape) < 2 or not np.all(np.isfinite(g)):
                raise ValueError(f"terrain grid must be a finite (H,W) array with H, W >= 2, got {g.shape}")
            g.setflags(write=False)
            object.__setattr__(self, "grid", g)

    def _grid_coords(self, x, y):
        gx = (np.asarray(x, dtype=float) - self.grid_origin[0]) / self.grid_step
        gy = (np.asarray(y, dtype=float) - self.grid_origin[1]) / self.grid_step
        h, w = self.grid.shape
        gx = np.clip(gx, 0, w - 1 - 1e-9)
        gy = np.clip(gy, 0, h - 1 - 1e-9)
        i0 = np.floor(gx).astype(int)
        j0 = np.floor(gy).astype(int)
        return gx - i0, gy - j0, i0, j0

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground height at (x, y), any broadcastable shapes."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        z = np.full(np.broadcast(x, y).shape, self.base)
        for a, kx, ky, ph in self.waves:
            z = z + a * np.sin(kx * x + ky * y + ph)
        if self.grid is not None:
            fx, fy, i, j = self._grid_coords(x, y)
            g = self.grid
            z = z + ((1 - fx) * (1 - fy) * g[j, i] + fx * (1 - fy) * g[j, i + 1]
                     + (1 - fx) * fy * g[j + 1, i] + fx * fy * g[j + 1, i + 1])
        return z

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dz/dx, dz/dy) at (x, y)."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        gx = np.zeros(np.broadcast(x, y).shape)
        gy = np.zeros_like(gx)
        for a, kx, ky, ph in self.waves:
            c = a * np.cos(kx * x + ky * y + ph)
            gx = gx + c * kx
            gy = gy + c * ky
        if self.grid is not None:
            fx, fy, i, j = self._grid_coords(x, y)
            g = self.grid
            gx = gx + ((1 - fy) * (g[j, i + 1] - g[j, i]) + fy * (g[j + 1, i + 1] - g[j + 1, i])) / self.grid_step
            gy = gy + ((1 - fx) * (g[j + 1, i] - g[j, i]) + fx * (g[j + 1, i + 1] - g[j, i + 1])) / self.grid_step
        return gx, gy


@dataclass(frozen=True)
class Box3d:
    """An upright box: building, parked or moving car, pole segment, light housing, mast arm.

    Attributes:
        center: (3,) centre of the box (m, world).
        size: (3,) length (along its yaw), width, height (m).
        yaw: heading of the length axis (rad, from world x toward y).
        color: (3,) RGB 0..255 of its sides.
        kind: ``building``, ``car``, ``pole``, ``arm``, ``light`` or ``sign``.
    """

    center: np.ndarray
    size: np.ndarray
    yaw: float = 0.0
    color: tuple[int, int, int] = (128, 128, 128)
    kind: str = "building"

    def corners(self) -> np.ndarray:
        """(8,3) corners: the 4 bottom ones counter-clockwise from (-l/2,-w/2), then the top."""
        l, w, h = (float(v) for v in self.size)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        xy = np.array([[-l, -w], [l, -w], [l, w], [-l, w]]) / 2.0
        xy = xy @ np.array([[c, s], [-s, c]])
        base = np.asarray(self.center, dtype=float) - [0, 0, h / 2.0]
        bottom = np.column_stack([xy + base[:2], np.full(4, base[2])])
        return np.concatenate([bottom, bottom + [0, 0, h]])


@dataclass(frozen=True)
class Tree:
    """A tree: a trunk (cylinder) and a round crown."""

    base: np.ndarray
    trunk_height: float = 2.5
    trunk_radius: float = 0.15
    crown_radius: float = 2.0
    color: tuple[int, int, int] = (60, 110, 50)


@dataclass(frozen=True)
class GroundPolygon:
    """A patch of ground seen from above: ``road``, ``sidewalk``, ``parking``, ``grass``,
    ``crosswalk`` (zebra stripes) or ``parking_bay`` (painted bay outline).

    ``polygon`` is (M,2) xy; height comes from the terrain.
    """

    kind: str
    polygon: np.ndarray


@dataclass(frozen=True)
class Marking:
    """Paint on the road along a polyline (the visible lane borders and more).

    Attributes:
        points: (M,2) xy centre line of the paint.
        width: paint width (m), 0.12 for thin and 0.25 for thick lines.
        pattern: ``solid``, ``dashed``, ``solid_solid``, ``solid_dashed``, ``dashed_solid``,
            ``dashed_dashed``, ``stop`` (a stop line).
        color: ``white`` or ``yellow``.
        wear: 0 (fresh) … 1 (almost gone); the renderer fades and breaks the paint by it.
        dash: (paint, gap) lengths in metres for dashed patterns.
        line_id: id of the map line string it paints, or -1.
    """

    points: np.ndarray
    width: float = 0.12
    pattern: str = "solid"
    color: str = "white"
    wear: float = 0.0
    dash: tuple[float, float] = (3.0, 6.0)
    line_id: int = -1


@dataclass(frozen=True)
class Curb:
    """A kerb stone along a road edge: a thin vertical step of ``height`` metres."""

    points: np.ndarray
    height: float = 0.12
    line_id: int = -1


@dataclass
class World:
    """A complete simulated world.

    Attributes:
        map: the HD map (what localization may use).
        terrain: ground height.
        ground: ground patches, drawn in order (later ones over earlier ones).
        markings: road paint.
        curbs: kerbs along road edges.
        boxes: static upright boxes (buildings, parked cars, poles, light housings, mast arms).
        trees: trees.
        bounds: (xmin, ymin, xmax, ymax) of everything, metres.
        seed: the seed it was built from.
        name: a label for reports.
    """

    map: HdMap
    terrain: Terrain
    ground: list[GroundPolygon] = field(default_factory=list)
    markings: list[Marking] = field(default_factory=list)
    curbs: list[Curb] = field(default_factory=list)
    boxes: list[Box3d] = field(default_factory=list)
    trees: list[Tree] = field(default_factory=list)
    bounds: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    seed: int = 0
    name: str = "city"
