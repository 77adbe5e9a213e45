"""Read Argoverse 2 vector maps (``log_map_archive_*.json``) without the ``av2`` package.

The schema (``av2.map.map_api``): ``lane_segments`` (by id: ``left_lane_boundary`` /
``right_lane_boundary`` as lists of ``{x, y, z}`` in city coordinates, metres; their
``left_lane_mark_type`` / ``right_lane_mark_type`` such as ``SOLID_WHITE``, ``DASHED_YELLOW``,
``NONE``; ``lane_type`` ``VEHICLE`` / ``BUS`` / ``BIKE``), ``drivable_areas`` (``area_boundary``
polygons) and ``pedestrian_crossings`` (``edge1``, ``edge2``). There are no traffic lights.

What is read: lane segments → lanelets (road, bus_lane, bicycle_lane) whose bounds keep their
marking (``NONE`` = no paint: virtual); the outline of the drivable areas is the road's edge, a
curb: an unpainted boundary that runs along it (within :data:`CURB_TOLERANCE_M`, for at least
:data:`CURB_SHARE` of its length) is a ``curbstone``. (A boundary is not cut where it leaves the
outline: the lane beside, which shares the opposite boundary, would have to be cut there too.)
Pedestrian crossings → crosswalk lanelets.

Frames: city coordinates are metres east/north of the city's origin (a UTM offset); they are
read as the ENU frame of that origin (``CITY_ORIGINS``, the av2 package's values) when the file
name names the city (``…____PIT_city_….json``, the sensor dataset's names) or ``city`` is given,
and moved to another chosen origin (``--origin``, a drive's ``map_origin``) through ECEF. Without
the city they are not geolocated: they are used as they are, about the chosen origin, else about
a nominal origin (lat 0, lon 0), which the caller is told.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..errors import MapError
from .frame import MapFrame, choose_map_frame
from .geodesy import T_ecef_enu, invert, transform
from .lanes import VIRTUAL, LaneMapBuilder, LineKind
from .model import GeoOrigin, HdMap, Lanelet

# Origins of the Argoverse 2 city frames (av2.geometry.utm.CITY_ORIGIN_LATLONG_DICT).
CITY_ORIGINS = {
    "ATX": (30.27464237939507, -97.7404457407424),
    "DTW": (42.29993066912924, -83.17555750783717),
    "MIA": (25.77452579915163, -80.19656914449405),
    "PAO": (37.416065, -122.13571963362166),
    "PIT": (40.44177902989321, -80.01294377242584),
    "WDC": (38.889377, -77.0355047439081),
}
CURB_TOLERANCE_M = 0.3     # m: an unpainted boundary this close to the drivable outline is the curb
CURB_SHARE = 0.5           # an unpainted boundary at least this much along the outline is the curb
MAX_EXTENT_M = 1e6
_LANE_SUBTYPES = {"VEHICLE": "road", "BUS": "bus_lane", "BIKE": "bicycle_lane"}
_CITY_IN_NAME = re.compile(r"____([A-Z]{3})_city_")


def mark_kind(mark: str) -> LineKind:
    """The :class:`LineKind` of an Argoverse 2 lane mark type (``NONE``: virtual; an unknown
    one: a border of unknown marking). Two-part marks read left part first along the lane."""
    mark = str(mark).upper()
    if mark in ("NONE", ""):
        return VIRTUAL
    parts = mark.split("_")
    color = parts[-1].lower()
    tags = (("color", color),) if color in ("yellow", "blue") else ()
    style = "_".join(parts[:-1])
    subtype = {"SOLID": "solid", "DASHED": "dashed", "DOUBLE_SOLID": "solid_solid",
               "DOUBLE_DASH": "dashed_dashed", "DASH_SOLID": "dashed_solid",
               "SOLID_DASH": "solid_dashed"}.get(style)
    if subtype is None or color not in ("white", "yellow", "blue"):
        return LineKind("line_thin", "unknown")
    return LineKind("line_thin", subtype, tags)


CURB = LineKind("curbstone", "high")


def _points(path: Path, raw, what: str, min_points: int = 0) -> np.ndarray:
    """(M,3) points of a list of ``{x, y, z}`` (z optional), checked finite."""
    if not isinstance(raw, list):
        raise MapError(path, f"{what}: expected a list of {{x, y, z}} points, got {type(raw).__name__}")
    try:
        P = np.array([[float(p["x"]), float(p["y"]), float(p.get("z", 0.0))] for p in raw], dtype=float).reshape(-1, 3)
    except (KeyError, TypeError, ValueError, AttributeError):
        raise MapError(path, f"{what}: a point is not {{x, y, z}} numbers") from None
    bad = ~np.all(np.isfinite(P) & (np.abs(P) <= MAX_EXTENT_M), axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise MapError(path, f"{what}: point {i} ({P[i].tolist()}) is not finite or lies more than "
                             f"{MAX_EXTENT_M / 1000:.0f} km from the city origin")
    if len(P) < min_points:
        raise MapError(path, f"{what}: needs at least {min_points} points, has {len(P)}")
    return P


def _items(path: Path, doc: dict, key: str) -> list[dict]:
    v = doc.get(key, {})
    items = list(v.values()) if isinstance(v, dict) else v
    if not isinstance(items, list) or not all(isinstance(x, dict) for x in items):
        raise MapError(path, f"{key} must be a mapping id → record (or a list of records)")
    return items


def _id(path: Path, rec: dict, what: str) -> int:
    try:
        return int(rec["id"])
    except (KeyError, TypeError, ValueError):
        raise MapError(path, f"{what} has no integer id") from None


def densify(P: np.ndarray, step: float) -> np.ndarray:
    """(K,3) points every ≤ ``step`` m along a polyline (M,3), its vertices kept."""
    out = [P[:1]]
    for a, b in zip(P[:-1], P[1:]):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * (np.arange(1, n + 1)[:, None] / n))
    return np.concatenate(out)


def outline_tree(areas: list[np.ndarray]) -> cKDTree | None:
    """KD-tree (xy) of the drivable areas' closed outlines, densified to 0.1 m."""
    pts = [densify(np.vstack([A, A[:1]]), 0.1)[:, :2] for A in areas if len(A) >= 2]
    return cKDTree(np.concatenate(pts)) if pts else None


def outline_share(P: np.ndarray, tree: cKDTree | None) -> float:
    """Share (0…1) of a boundary's (M,3) length that runs along the drivable outline (within
    :data:`CURB_TOLERANCE_M`)."""
    if tree is None or len(P) < 2:
        return 0.0
    Q = densify(P, 0.25)
    on = tree.query(Q[:, :2])[0] <= CURB_TOLERANCE_M
    seg = np.linalg.norm(np.diff(Q, axis=0), axis=1)
    return float(seg[on[:-1] & on[1:]].sum() / max(seg.sum(), 1e-12))


def boundary_kind(P: np.ndarray, mark: str, tree: cKDTree | None) -> LineKind:
    """The kind of a lane boundary: its marking; an unpainted one that runs along the drivable
    outline for at least :data:`CURB_SHARE` of its length is the curb."""
    kind = mark_kind(mark)
    if kind.visible or kind.subtype == "unknown":
        return kind
    return CURB if outline_share(P, tree) >= CURB_SHARE else kind


def _load(path: Path) -> dict:
    if not path.exists():
        raise MapError(path, "file not found")
    if path.is_dir():
        raise MapError(path, "is a directory, not an Argoverse 2 log_map_archive_*.json")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise MapError(path, f"cannot read it as text ({e})") from None
    if not text.strip():
        raise MapError(path, "file is empty")
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise MapError(path, f"malformed or truncated JSON at line {e.lineno} ({e.msg})") from None
    if not isinstance(doc, dict) or "lane_segments" not in doc:
        raise MapError(path, "has no lane_segments: not an Argoverse 2 vector map")
    return doc


def city_of(path: Path, city: str | None = None) -> str | None:
    """The city code (``PIT``, ``MIA``, …) given, or named in the file name, or None."""
    if city is not None:
        c = str(city).upper()
        if c not in CITY_ORIGINS:
            raise MapError(path, f"unknown Argoverse 2 city {city!r} (one of {', '.join(sorted(CITY_ORIGINS))})")
        return c
    m = _CITY_IN_NAME.search(path.name)
    return m.group(1) if m and m.group(1) in CITY_ORIGINS else None


def read_av2_frame(path: str | os.PathLike, origin: GeoOrigin | None = None,
                   sequence_origin: GeoOrigin | None = None, *, require_road: bool = True,
                   note=None, city: str | None = None) -> tuple[HdMap, MapFrame]:
    """Load an Argoverse 2 vector map in the frame of
    :func:`~sparseloc.maps.frame.choose_map_frame` (the map's own origin: its city's); as
    :func:`sparseloc.maps.read_map`.

    Raises:
        MapError: one line naming the file and what is wrong (not JSON, no ``lane_segments``, a
            record without id or boundary, a point not finite, no road lane).
    """
    path = Path(path)
    doc = _load(path)
    code = city_of(path, city)
    own = GeoOrigin(*CITY_ORIGINS[code], 0.0) if code else None
    frame = choose_map_frame(origin, sequence_origin, own)
    say = None
    if own is not None and frame.source != "map":
        T = invert(T_ecef_enu(frame.origin)) @ T_ecef_enu(own)
    else:
        T = np.eye(4)
        if frame.origin is None:
            frame = MapFrame(GeoOrigin(0.0, 0.0, 0.0), "extent")
            say = (f"note: {path}: no city in its name (…____PIT_city_….json) and no --origin or map_origin: "
                   "its city coordinates are used as they are, about a nominal origin (lat 0, lon 0)")
        elif own is None:
            frame = MapFrame(frame.origin, frame.source)

    def local(P):
        return transform(T, P) if len(P) else P

    segments = _items(path, doc, "lane_segments")
    if not segments:
        raise MapError(path, "lane_segments is empty")
    areas = _items(path, doc, "drivable_areas")
    crossings = _items(path, doc, "pedestrian_crossings")
    reserved = {_id(path, r, "a lane segment") for r in segments}
    reserved |= {_id(path, r, "a drivable area") for r in areas}
    reserved |= {_id(path, r, "a pedestrian crossing") for r in crossings}
    b = LaneMapBuilder(reserved=set(reserved))
    outlines = [local(_points(path, a.get("area_boundary"), f"drivable area {_id(path, a, 'a drivable area')}: area_boundary"))
                for a in areas]
    tree = outline_tree(outlines)

    for seg in sorted(segments, key=lambda r: int(r["id"])):
        sid = int(seg["id"])
        bounds = []
        for side in ("left", "right"):
            P = local(_points(path, seg.get(f"{side}_lane_boundary"), f"lane segment {sid}: {side}_lane_boundary", 2))
            bounds.append((P, [(1.0, boundary_kind(P, seg.get(f"{side}_lane_mark_type", "NONE"), tree))]))
        lane_type = str(seg.get("lane_type", "VEHICLE")).upper()
        attrs = {"is_intersection": "yes"} if seg.get("is_intersection") else {}
        b.add_lane(sid, bounds[0][0], bounds[0][1], bounds[1][0], bounds[1][1],
                   _LANE_SUBTYPES.get(lane_type, "road"), (), attrs)
    for pc in crossings:
        cid = _id(path, pc, "a pedestrian crossing")
        e1 = local(_points(path, pc.get("edge1"), f"pedestrian crossing {cid}: edge1", 2))
        e2 = local(_points(path, pc.get("edge2"), f"pedestrian crossing {cid}: edge2", 2))
        b.lanelets[cid] = Lanelet(cid, b.free_line(e1, VIRTUAL), b.free_line(e2, VIRTUAL), "crosswalk")

    hd = b.build(frame.origin)
    if require_road and not hd.road_lanelets:
        raise MapError(path, f"map has no vehicle lanes (it has {len(hd.lanelets)} lanes and crossings of other kinds)")
    if note is not None and (say or frame.note(path)):
        note(say or frame.note(path))
    return hd, frame


def read_av2_map(path: str | os.PathLike, origin: GeoOrigin | None = None, *, city: str | None = None,
                 require_road: bool = True) -> HdMap:
    """An Argoverse 2 ``log_map_archive_*.json`` as an :class:`HdMap`; see :func:`read_av2_frame`."""
    return read_av2_frame(path, origin, require_road=require_road, city=city)[0]
