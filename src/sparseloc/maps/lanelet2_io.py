"""Read and write :class:`HdMap` as Lanelet2 OSM files through the ``lanelet2`` package.

Lane borders are the physically visible bounds of road lanelets; traffic lights come from
``traffic_light`` line strings (their ``height`` tag) and the ``traffic_light`` regulatory
elements that refer to them. Coordinates are local ENU (``LocalCartesianProjector``) around the
map origin, chosen by the rule of :mod:`sparseloc.maps.frame` (:func:`read_map`): the caller's,
else the map's own ``<geoReference>``, else the centre of the map's latitude/longitude extent.
"""

from __future__ import annotations

import os
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..errors import MapError
from .frame import MapFrame, choose_map_frame
from .model import (
    DEFAULT_LIGHT_HEIGHT,
    GeoOrigin,
    HdMap,
    Lanelet,
    LineString,
    TrafficLight,
    TrafficLightRule,
)

_RESERVED_LINE_TAGS = ("type", "subtype")
_RESERVED_LIGHT_TAGS = ("type", "subtype", "height")
_RESERVED_LANELET_TAGS = ("type", "subtype")
MAX_ELEVATION = 1e4      # m: a node's ``ele`` beyond this is not on Earth's surface
MAX_EXTENT_M = 1e6       # m: a map point this far from the origin is an error, not a city


def _projector(origin: GeoOrigin):
    from lanelet2.io import Origin
    from lanelet2.projection import LocalCartesianProjector

    return LocalCartesianProjector(Origin(origin.lat, origin.lon, origin.alt))


def _geo_reference(text: str) -> GeoOrigin | None:
    """The origin ``+lat_0`` / ``+lon_0`` of a PROJ string (a ``<geoReference>``), or None."""
    vals = dict(re.findall(r"\+(lat_0|lon_0)=([-+0-9.eE]+)", text or ""))
    try:
        lat, lon = float(vals["lat_0"]), float(vals["lon_0"])
    except (KeyError, ValueError):
        return None
    if not (np.isfinite(lat) and np.isfinite(lon) and abs(lat) <= 90 and abs(lon) <= 180):
        return None
    return GeoOrigin(lat=lat, lon=lon, alt=0.0)


def _scan_osm(path: Path) -> tuple[GeoOrigin, GeoOrigin | None]:
    """Check that ``path`` is well-formed OSM XML with sane coordinates; return the centre of
    its node extent and the map's own origin (``<geoReference>``, None without one).

    Raises:
        MapError: missing, empty, not XML, not OSM, no nodes, or a node whose lat/lon/ele is
            missing, not finite or out of range (the node is named).
    """
    if not path.exists():
        raise MapError(path, "file not found")
    if path.is_dir():
        raise MapError(path, "is a directory, not a Lanelet2 .osm file")
    if path.stat().st_size == 0:
        raise MapError(path, "file is empty")
    lat_min = lon_min = np.inf
    lat_max = lon_max = -np.inf
    ele_min = np.inf
    without_ele = False
    root_tag = None
    own = None
    try:
        for event, elem in ET.iterparse(path, events=("start", "end")):
            if event == "start":
                if root_tag is None:
                    root_tag = elem.tag
                    if root_tag != "osm":
                        raise MapError(path, f"not an OSM file (root element <{root_tag}>)")
                continue
            if elem.tag == "geoReference" and own is None:
                own = _geo_reference((elem.text or "") + " " + elem.attrib.get("v", ""))
            if elem.tag == "node":
                nid = elem.attrib.get("id", "?")
                try:
                    lat, lon = float(elem.attrib["lat"]), float(elem.attrib["lon"])
                except (KeyError, ValueError):
                    raise MapError(path, f"node {nid} has no valid lat/lon")
                if not (np.isfinite(lat) and np.isfinite(lon) and abs(lat) <= 90 and abs(lon) <= 180):
                    raise MapError(path, f"node {nid}: lat/lon ({elem.attrib['lat']}, {elem.attrib['lon']}) "
                                         "is not finite or out of range")
                lat_min, lat_max = min(lat_min, lat), max(lat_max, lat)
                lon_min, lon_max = min(lon_min, lon), max(lon_max, lon)
                has_ele = False
                for tag in elem.iter("tag"):
                    if tag.attrib.get("k") == "ele":
                        try:
                            ele = float(tag.attrib.get("v", ""))
                        except ValueError:
                            continue
                        if not (np.isfinite(ele) and abs(ele) <= MAX_ELEVATION):
                            raise MapError(path, f"node {nid}: elevation {tag.attrib.get('v')} m is not "
                                                 "finite or not on Earth's surface")
                        ele_min = min(ele_min, ele)
                        has_ele = True
                without_ele |= not has_ele
            if elem.tag in ("node", "way", "relation"):
                elem.clear()
    except ET.ParseError as e:
        line = e.position[0] if hasattr(e, "position") else "?"
        raise MapError(path, f"malformed or truncated XML at line {line} ({e.msg if hasattr(e, 'msg') else e})")
    except OSError as e:
        raise MapError(path, f"cannot read ({e.strerror or e})")
    if not np.isfinite(lat_min):
        raise MapError(path, "map has no nodes")
    # Lanelet2 reads a node without ``ele`` at height 0: such nodes count as 0 here too
    alt = 0.0 if not np.isfinite(ele_min) else float(min(ele_min, 0.0) if without_ele else ele_min)
    return GeoOrigin(lat=0.5 * (lat_min + lat_max), lon=0.5 * (lon_min + lon_max), alt=alt), own


def _points(ls, path: Path | None = None, name: str = "") -> np.ndarray:
    """(M,3) points of a Lanelet2 line string; with ``path``, checked to be finite and within
    :data:`MAX_EXTENT_M` of the origin (else MapError naming the element and its point)."""
    P = np.array([(p.x, p.y, p.z) for p in ls], dtype=float).reshape(-1, 3)
    if path is not None:
        bad = ~np.all(np.isfinite(P) & (np.abs(P) <= MAX_EXTENT_M), axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise MapError(path, f"{name}: point {ls[i].id} at {P[i].round(1).tolist()} m is not finite or "
                                 f"lies more than {MAX_EXTENT_M / 1000:.0f} km from the map's origin")
    return P


def _element(path: Path, build):
    """``build()``, with the model's ValueError (a malformed element) as a MapError."""
    try:
        return build()
    except ValueError as e:
        raise MapError(path, str(e)) from None


def _attrs(attributes, reserved) -> dict[str, str]:
    return {str(k): str(v) for k, v in attributes.items() if k not in reserved}


def _tag(attributes, key: str, default: str = "") -> str:
    return str(attributes[key]) if key in attributes else default


def read_lanelet2(path: str | os.PathLike, origin: GeoOrigin | None = None, *,
                  require_road: bool = True) -> HdMap:
    """Load a Lanelet2 OSM map about ``origin``; default: the map's own ``<geoReference>``,
    else the centre of its lat/lon extent at the lowest ``ele`` of its nodes (a node without
    ``ele`` is at 0, as Lanelet2 reads it). See :func:`read_map` for the whole frame rule.

    Raises:
        MapError: one line naming the file and what is wrong with it.
    """
    return read_map(path, origin, require_road=require_road)[0]


def read_map(path: str | os.PathLike, origin: GeoOrigin | None = None,
             sequence_origin: GeoOrigin | None = None, *,
             require_road: bool = True, note=None) -> tuple[HdMap, MapFrame]:
    """Load a map in the frame chosen by :func:`~sparseloc.maps.frame.choose_map_frame`.

    Args:
        path: the Lanelet2 ``.osm`` file.
        origin: the user's origin (``--origin``); wins over everything.
        sequence_origin: the drive's own ``map_origin`` (used when ``origin`` is None).
        require_road: raise when the map has no road lanelet (a localization map needs one).
        note: called with :meth:`MapFrame.note`'s line when there is one (the frame fell back
            to the extent centre), for the caller to show the user.
    Returns:
        the map and its :class:`MapFrame`.
    Raises:
        MapError: one line naming the file and what is wrong with it (also for a point that is
            not finite or lies absurdly far from the origin).
    """
    import lanelet2

    path = Path(path)
    extent_origin, own = _scan_osm(path)
    frame = choose_map_frame(origin, sequence_origin, own)
    origin = frame.origin or extent_origin
    frame = MapFrame(origin, frame.source)
    try:
        lmap, _errors = lanelet2.io.loadRobust(str(path), _projector(origin))
    except RuntimeError as e:
        raise MapError(path, f"lanelet2 cannot parse it ({str(e).strip().splitlines()[0]})")

    lines: dict[int, LineString] = {}
    lights: dict[int, TrafficLight] = {}
    for ls in lmap.lineStringLayer:
        a = ls.attributes
        typ = _tag(a, "type")
        if len(ls) == 0:
            continue
        if typ == "traffic_light":
            if len(ls) < 2:
                continue
            try:
                height = float(_tag(a, "height", str(DEFAULT_LIGHT_HEIGHT)))
            except ValueError:
                raise MapError(path, f"traffic light {ls.id} has a non-numeric height {a['height']!r}")
            lights[ls.id] = _element(path, lambda: TrafficLight(
                id=ls.id, points=_points(ls, path, f"traffic light {ls.id}"), height=height,
                subtype=_tag(a, "subtype"), attributes=_attrs(a, _RESERVED_LIGHT_TAGS)))
        else:
            lines[ls.id] = _element(path, lambda: LineString(
                id=ls.id, points=_points(ls, path, f"line {ls.id}"), type=typ,
                subtype=_tag(a, "subtype"), attributes=_attrs(a, _RESERVED_LINE_TAGS)))

    rules: dict[int, TrafficLightRule] = {}
    for reg in lmap.regulatoryElementLayer:
        if _tag(reg.attributes, "subtype") != "traffic_light" or not hasattr(reg, "trafficLights"):
            continue
        light_ids = tuple(t.id for t in reg.trafficLights if t.id in lights)
        stop = reg.stopLine
        stop_id = stop.id if stop is not None and stop.id in lines else None
        rules[reg.id] = TrafficLightRule(id=reg.id, lights=light_ids, stop_line=stop_id)

    lanelets: dict[int, Lanelet] = {}
    facing_hint: dict[int, np.ndarray] = {}
    for ll in lmap.laneletLayer:
        a = ll.attributes
        left, right = ll.leftBound, ll.rightBound
        for b in (left, right):
            if b.id not in lines:  # a bound with zero points or typed like a light: keep it
                lines[b.id] = LineString(id=b.id, points=_points(b, path, f"line {b.id}"),
                                         type=_tag(b.attributes, "type"),
                                         subtype=_tag(b.attributes, "subtype"),
                                         attributes=_attrs(b.attributes, _RESERVED_LINE_TAGS))
        regs = tuple(r.id for r in ll.regulatoryElements if r.id in rules)
        lanelets[ll.id] = Lanelet(
            id=ll.id, left=left.id, right=right.id, subtype=_tag(a, "subtype", "road"),
            left_inverted=bool(left.inverted()), right_inverted=bool(right.inverted()),
            regulatory=regs, attributes=_attrs(a, _RESERVED_LANELET_TAGS))
        if regs and len(ll.centerline) >= 2:
            c = _points(ll.centerline)
            d = c[-1] - c[-2]
            for r in regs:
                for t in rules[r].lights:
                    facing_hint.setdefault(t, -d)

    # A rule's lanelet fixes which side of its line string a light faces.
    for tid, hint in facing_hint.items():
        t = lights[tid]
        if float(np.dot(t.facing[:2], hint[:2])) < 0:
            lights[tid] = TrafficLight(id=t.id, points=t.points, height=t.height,
                                       facing=-t.facing, subtype=t.subtype,
                                       attributes=t.attributes)

    hd = HdMap(origin=origin, lines=lines, lanelets=lanelets, traffic_lights=lights, rules=rules)
    if require_road and not hd.road_lanelets:
        n = len(lanelets)
        raise MapError(path, "map has no road lanelets" + (f" (it has {n} lanelets of other subtypes)" if n else ""))
    if note is not None and frame.note(path):
        note(frame.note(path))
    return hd, frame


def to_lanelet2_map(hd: HdMap):
    """Build a ``lanelet2.core.LaneletMap`` of ``hd`` (for writing, or for Lanelet2's routing).

    Points at the same position (to 1 mm) become one shared point, so that lanelets whose
    bounds meet are connected for Lanelet2's routing graph.
    """
    from lanelet2.core import (
        AttributeMap,
        LaneletMap,
        LineString3d,
        Point3d,
        TrafficLight as LLTrafficLight,
    )
    from lanelet2.core import Lanelet as LLLanelet

    ids = list(hd.lines) + list(hd.lanelets) + list(hd.traffic_lights) + list(hd.rules)
    next_id = [max(ids, default=0) + 1]
    shared: dict[tuple[int, int, int], Point3d] = {}

    def point(xyz) -> Point3d:
        key = tuple(int(round(v * 1000.0)) for v in xyz)
        p = shared.get(key)
        if p is None:
            p = Point3d(next_id[0], float(xyz[0]), float(xyz[1]), float(xyz[2]))
            next_id[0] += 1
            shared[key] = p
        return p

    def linestring(id_, pts, tags) -> LineString3d:
        return LineString3d(id_, [point(x) for x in pts], AttributeMap(tags))

    ll_lines = {}
    for ls in hd.lines.values():
        tags = {"type": ls.type, **({"subtype": ls.subtype} if ls.subtype else {}), **ls.attributes}
        ll_lines[ls.id] = linestring(ls.id, ls.points, tags)
    ll_lights = {}
    for t in hd.traffic_lights.values():
        tags = {"type": "traffic_light", **({"subtype": t.subtype} if t.subtype else {}),
                "height": repr(float(t.height)), **t.attributes}
        ll_lights[t.id] = linestring(t.id, t.points, tags)
    ll_rules = {}
    for r in hd.rules.values():
        stop = ll_lines[r.stop_line] if r.stop_line is not None else None
        lights = [ll_lights[i] for i in r.lights]
        ll_rules[r.id] = (LLTrafficLight(r.id, AttributeMap(), lights, stop) if stop is not None
                          else LLTrafficLight(r.id, AttributeMap(), lights))

    lmap = LaneletMap()
    for ll in hd.lanelets.values():
        left = ll_lines[ll.left].invert() if ll.left_inverted else ll_lines[ll.left]
        right = ll_lines[ll.right].invert() if ll.right_inverted else ll_lines[ll.right]
        tags = {"type": "lanelet", "subtype": ll.subtype, **ll.attributes}
        lanelet = LLLanelet(ll.id, left, right, AttributeMap(tags))
        for r in ll.regulatory:
            lanelet.addRegulatoryElement(ll_rules[r])
        lmap.add(lanelet)
    used = {ll.left for ll in hd.lanelets.values()} | {ll.right for ll in hd.lanelets.values()}
    for ls_id, ls in ll_lines.items():
        if ls_id not in used:
            lmap.add(ls)
    for t in ll_lights.values():
        lmap.add(t)
    for r in ll_rules.values():
        lmap.add(r)
    return lmap


def write_lanelet2(hd: HdMap, path: str | os.PathLike) -> Path:
    """Write ``hd`` as a Lanelet2 OSM file (coordinates through the map's own origin).

    Bounds that meet share their points (see :func:`to_lanelet2_map`). The file is written to a
    temporary name and renamed, so an interrupted write never leaves a half map under ``path``.
    """
    import lanelet2

    path = Path(path)
    lmap = to_lanelet2_map(hd)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial.osm")
    errors = lanelet2.io.writeRobust(str(tmp), lmap, _projector(hd.origin))
    if errors:
        tmp.unlink(missing_ok=True)
        raise MapError(path, f"lanelet2 could not write the map: {errors[0]}")
    os.replace(tmp, path)
    return path
