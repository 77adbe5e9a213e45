"""The sparse HD map: lane borders (3D polylines with their kind) and traffic lights (3D boxes).

Everything is in the local metric world frame (ENU, z up) of :attr:`HdMap.origin`. The model
mirrors the Lanelet2 primitives it comes from, so that a map read and written again is the same
map: line strings keep their Lanelet2 ``type``/``subtype`` (and any other tags), lanelets keep
their bounds, and traffic lights keep the line string they are drawn as.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

# Lanelet2 line types that are physically visible on or beside the road. ``virtual`` lines (and
# anything not listed) are bounds only in the map, not in the image.
VISIBLE_BORDER_TYPES = frozenset({
    "line_thin", "line_thick", "curbstone", "road_border", "guard_rail", "wall", "fence",
})
# Lanelet subtypes a car drives on.
ROAD_SUBTYPES = frozenset({"road", "highway", "play_street", "emergency_lane", "bus_lane"})
DOUBLE_SUBTYPES = frozenset({"solid_solid", "solid_dashed", "dashed_solid", "dashed_dashed"})

DEFAULT_LIGHT_HEIGHT = 1.0   # m, when a traffic_light line string has no ``height`` tag
DEFAULT_LIGHT_DEPTH = 0.3    # m, housing depth (Lanelet2 does not store it)



def border_kind(line_type: str, subtype: str = "") -> str:
    """Readable kind of a visible border: solid, dashed, double, curb, road_border, barrier, and
    unknown (a marking whose style the map does not say, subtype ``unknown``)."""
    if line_type in ("line_thin", "line_thick"):
        if subtype == "unknown":
            return "unknown"
        if subtype in DOUBLE_SUBTYPES:
            return "double"
        return "dashed" if subtype == "dashed" else "solid"
    if line_type == "curbstone":
        return "curb"
    if line_type == "road_border":
        return "road_border"
    if line_type in VISIBLE_BORDER_TYPES:
        return "barrier"
    return line_type or "unknown"


def _frozen_points(points, name: str, min_points: int) -> np.ndarray:
    P = np.array(points, dtype=float, copy=True)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) < min_points:
        raise ValueError(f"{name}: expected ({min_points}+,3) points, got shape {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError(f"{name}: points are not finite")
    P.setflags(write=False)
    return P


@dataclass(frozen=True)
class GeoOrigin:
    """Geographic origin of the local ENU frame (degrees, metres)."""

    lat: float
    lon: float
    alt: float = 0.0


@dataclass(frozen=True, eq=False)
class LineString:
    """A Lanelet2 line string: (M,3) points with its ``type`` and ``subtype`` tags.

    M may be 0: a lanelet whose bound is missing in the file keeps an empty bound.
    """

    id: int
    points: np.ndarray
    type: str
    subtype: str = ""
    attributes: MappingProxyType = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "points", _frozen_points(self.points, f"line {self.id}", 0))
        object.__setattr__(self, "attributes", MappingProxyType(dict(self.attributes)))

    @property
    def visible(self) -> bool:
        """Whether the line is physically visible (a marking, curb, road edge, barrier)."""
        return self.type in VISIBLE_BORDER_TYPES

    @property
    def kind(self) -> str:
        return border_kind(self.type, self.subtype)

    @property
    def length(self) -> float:
        if len(self.points) < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())

    def __eq__(self, other) -> bool:
        return (isinstance(other, LineString) and self.id == other.id and self.type == other.type
                and self.subtype == other.subtype and dict(self.attributes) == dict(other.attributes)
                and self.points.shape == other.points.shape
                and np.allclose(self.points, other.points, atol=1e-5))


@dataclass(frozen=True)
class Lanelet:
    """A lanelet: ids of its left and right bound line strings and its tags.

    ``left_inverted``/``right_inverted`` say whether the bound runs against the lanelet's
    direction. ``regulatory`` holds the ids of its traffic-light rules.
    """

    id: int
    left: int
    right: int
    subtype: str = "road"
    left_inverted: bool = False
    right_inverted: bool = False
    regulatory: tuple[int, ...] = ()
    attributes: MappingProxyType = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "regulatory", tuple(int(r) for r in self.regulatory))
        object.__setattr__(self, "attributes", MappingProxyType(dict(self.attributes)))

    @property
    def is_road(self) -> bool:
        return self.subtype in ROAD_SUBTYPES

    def __eq__(self, other) -> bool:
        return (isinstance(other, Lanelet) and self.id == other.id and self.left == other.left
                and self.right == other.right and self.subtype == other.subtype
                and self.left_inverted == other.left_inverted
                and self.right_inverted == other.right_inverted
                and sorted(self.regulatory) == sorted(other.regulatory)
                and dict(self.attributes) == dict(other.attributes))

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, eq=False)
class TrafficLight:
    """A traffic light as a 3D box, and the Lanelet2 line string it is drawn as.

    Lanelet2 draws a light as a line string along the bottom edge of its housing with a
    ``height`` tag. Its points run left to right as seen by an approaching driver, so the light
    faces ``(d_y, -d_x, 0)`` for the line direction d; a rule's lanelet overrides the sign.

    Attributes:
        id: id of the ``traffic_light`` line string.
        points: (M,3) bottom edge of the housing (M ≥ 2).
        height: vertical size of the housing (m).
        facing: (3,) unit vector the lamps shine toward (horizontal).
        subtype: Lanelet2 subtype (e.g. ``red_yellow_green``).
    """

    id: int
    points: np.ndarray
    height: float = DEFAULT_LIGHT_HEIGHT
    facing: np.ndarray | None = None
    subtype: str = "red_yellow_green"
    attributes: MappingProxyType = field(default_factory=dict)

    def __post_init__(self) -> None:
        P = _frozen_points(self.points, f"traffic light {self.id}", 2)
        object.__setattr__(self, "points", P)
        object.__setattr__(self, "height", float(self.height))
        if not np.isfinite(self.height) or self.height <= 0:
            raise ValueError(f"traffic light {self.id}: height must be positive, got {self.height}")
        facing = line_normal(P) if self.facing is None else np.asarray(self.facing, dtype=float)
        facing = facing / max(np.linalg.norm(facing), 1e-12)
        facing.setflags(write=False)
        object.__setattr__(self, "facing", facing)
        object.__setattr__(self, "attributes", MappingProxyType(dict(self.attributes)))

    @classmethod
    def from_box(cls, id: int, center, width: float, height: float, facing,
                 subtype: str = "red_yellow_green") -> "TrafficLight":
        """A light whose housing has its centre at ``center`` and faces ``facing`` (horizontal)."""
        c = np.asarray(center, dtype=float)
        f = np.array([facing[0], facing[1], 0.0], dtype=float)
        f /= np.linalg.norm(f)
        d = np.array([-f[1], f[0], 0.0])      # left-to-right direction: facing rotated +90°
        bottom = c - np.array([0.0, 0.0, height / 2.0])
        pts = np.stack([bottom - d * width / 2.0, bottom + d * width / 2.0])
        return cls(id=id, points=pts, height=height, facing=f, subtype=subtype)

    @property
    def width(self) -> float:
        return float(np.linalg.norm(self.points[-1, :2] - self.points[0, :2]))

    @property
    def center(self) -> np.ndarray:
        """(3,) centre of the housing."""
        mid = 0.5 * (self.points[0] + self.points[-1])
        return mid + np.array([0.0, 0.0, self.height / 2.0])

    @property
    def size(self) -> np.ndarray:
        """(3,) width (along the line), depth, height in metres."""
        return np.array([self.width, DEFAULT_LIGHT_DEPTH, self.height])

    def corners(self) -> np.ndarray:
        """(4,3) corners of the front face: bottom-left, bottom-right, top-right, top-left."""
        up = np.array([0.0, 0.0, self.height])
        a, b = self.points[0], self.points[-1]
        return np.stack([a, b, b + up, a + up])

    def __eq__(self, other) -> bool:
        return (isinstance(other, TrafficLight) and self.id == other.id
                and self.subtype == other.subtype and abs(self.height - other.height) < 1e-9
                and self.points.shape == other.points.shape
                and np.allclose(self.points, other.points, atol=1e-5)
                and np.allclose(self.facing, other.facing, atol=1e-4)
                and dict(self.attributes) == dict(other.attributes))


def line_normal(points: np.ndarray) -> np.ndarray:
    """Horizontal unit normal ``(d_y, -d_x, 0)`` of a line from its first to its last point."""
    d = np.asarray(points[-1, :2] - points[0, :2], dtype=float)
    n = np.array([d[1], -d[0], 0.0])
    return n / max(np.linalg.norm(n), 1e-12)


@dataclass(frozen=True)
class TrafficLightRule:
    """A Lanelet2 ``traffic_light`` regulatory element: its lights and optional stop line."""

    id: int
    lights: tuple[int, ...]
    stop_line: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "lights", tuple(int(i) for i in self.lights))


@dataclass
class HdMap:
    """A sparse HD map in the local world frame of ``origin``.

    Attributes:
        origin: geographic origin of the local ENU frame.
        lines: every line string the lanelets and rules use, by id (visible or not).
        lanelets: every lanelet by id (road or not).
        traffic_lights: traffic lights by the id of their line string.
        rules: traffic-light regulatory elements by id.
    """

    origin: GeoOrigin
    lines: dict[int, LineString] = field(default_factory=dict)
    lanelets: dict[int, Lanelet] = field(default_factory=dict)
    traffic_lights: dict[int, TrafficLight] = field(default_factory=dict)
    rules: dict[int, TrafficLightRule] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for ll in self.lanelets.values():
            for b in (ll.left, ll.right):
                if b not in self.lines:
                    raise ValueError(f"lanelet {ll.id} refers to missing line {b}")
            for r in ll.regulatory:
                if r not in self.rules:
                    raise ValueError(f"lanelet {ll.id} refers to missing rule {r}")
        for rule in self.rules.values():
            for t in rule.lights:
                if t not in self.traffic_lights:
                    raise ValueError(f"rule {rule.id} refers to missing traffic light {t}")
            if rule.stop_line is not None and rule.stop_line not in self.lines:
                raise ValueError(f"rule {rule.id} refers to missing stop line {rule.stop_line}")

    @property
    def road_lanelets(self) -> list[Lanelet]:
        return [ll for ll in self.lanelets.values() if ll.is_road]

    @property
    def lane_borders(self) -> list[LineString]:
        """Visible bounds of road lanelets and every ``road_border`` line (the road's edge, also
        where it bounds no lanelet: an intersection's corners), each line once, ordered by id."""
        ids = {b for ll in self.road_lanelets for b in (ll.left, ll.right)}
        ids |= {i for i, ls in self.lines.items() if ls.type == "road_border"}
        return [self.lines[i] for i in sorted(ids) if self.lines[i].visible]

    @property
    def lanelets_missing_bounds(self) -> list[int]:
        """Ids of lanelets whose left or right bound has no points."""
        return [ll.id for ll in self.lanelets.values()
                if not len(self.lines[ll.left].points) or not len(self.lines[ll.right].points)]

    def lane_border_length_by_kind(self) -> dict[str, float]:
        """Total visible lane-border length (m) per :func:`border_kind`, sorted by kind."""
        out: dict[str, float] = {}
        for ls in self.lane_borders:
            out[ls.kind] = out.get(ls.kind, 0.0) + ls.length
        return dict(sorted(out.items()))

    def extent(self) -> tuple[np.ndarray, np.ndarray]:
        """(min (3,), max (3,)) of every line and light point."""
        pts = [ls.points for ls in self.lines.values() if len(ls.points)] + [
            t.points for t in self.traffic_lights.values()]
        if not pts:
            z = np.zeros(3)
            return z, z
        P = np.concatenate(pts)
        return P.min(axis=0), P.max(axis=0)

    def __eq__(self, other) -> bool:
        if not isinstance(other, HdMap):
            return NotImplemented
        return (abs(self.origin.lat - other.origin.lat) < 1e-9
                and abs(self.origin.lon - other.origin.lon) < 1e-9
                and abs(self.origin.alt - other.origin.alt) < 1e-6
                and self.lines == other.lines and self.lanelets == other.lanelets
                and self.traffic_lights == other.traffic_lights and self.rules == other.rules)
