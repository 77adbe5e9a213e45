"""Write an :class:`HdMap` as a Lyft Level 5 semantic map (``semantic_map.pb`` + ``meta.json``).

The inverse of :mod:`sparseloc.maps.lyft_io`, in l5kit's conventions: every element shares one
``geo_frame`` (the map origin rounded to 1e-7 degrees, height 0, as l5kit reads it); points are
cumulative ENU deltas in whole centimetres (rounded from the absolute positions, so the error
does not add up along a line: at most 5 mm per axis). Road (and bus, bicycle) lanelets become
lanes with their bounds in driving direction and the bounds' marking as ``divider_type``;
traffic lights become ``traffic_light`` elements whose points are the four corners of the
housing's front face, listed so that the first two run left to right for a driver who faces
them; a rule's stop line becomes a ``stop_line`` element; each lane lists its rules' lights and
stop line in ``traffic_controls``. ``meta.json`` holds ``world_to_ecef``: the map's local ENU
frame, so that l5kit (and sparseloc) read the map in the drive's frame.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..maps import GeoOrigin, HdMap, ROAD_SUBTYPES
from ..maps.geodesy import T_ecef_enu, invert, transform
from ..maps.lyft_io import META_FILE, kind_divider, lyft_schema
from ..maps.model import line_normal

LYFT_MAP_FILE = "semantic_map.pb"
_LANE_SUBTYPES = ROAD_SUBTYPES | {"bicycle_lane"}
_INT32 = 2 ** 31 - 1


def shared_frame(origin: GeoOrigin) -> GeoOrigin:
    """The ``geo_frame`` origin all elements use: ``origin`` on the 1e-7 degree grid, height 0."""
    return GeoOrigin(round(origin.lat * 1e7) / 1e7, round(origin.lon * 1e7) / 1e7, 0.0)


def centimetre_deltas(P_frame: np.ndarray) -> tuple[list[int], list[int], list[int]]:
    """Cumulative deltas (x, y, z lists of int) in cm of points (M,3) given in metres in the
    element's ENU frame; each point is rounded to the centimetre grid on its own."""
    c = np.round(np.asarray(P_frame, dtype=float).reshape(-1, 3) * 100.0).astype(np.int64)
    d = np.diff(c, axis=0, prepend=np.zeros((1, 3), dtype=np.int64))
    if len(d) and np.abs(d).max() > _INT32:
        raise ValueError("a map point is too far from the map origin for the Lyft format")
    return d[:, 0].tolist(), d[:, 1].tolist(), d[:, 2].tolist()


def _set_frame(geo_frame, frame: GeoOrigin) -> None:
    geo_frame.origin.lat_e7 = int(round(frame.lat * 1e7))
    geo_frame.origin.lng_e7 = int(round(frame.lon * 1e7))
    geo_frame.bearing_degrees = 0.0


def light_corners(light) -> np.ndarray:
    """(4,3) front-face corners of a light, the first two running left to right as seen by a
    driver facing it (so that their line normal is the light's facing)."""
    C = light.corners()
    if float(np.dot(line_normal(C[:2])[:2], light.facing[:2])) < 0:
        C = C[[1, 0, 3, 2]]
    return C


def to_fragment(hd: HdMap):
    """The map as an ``l5kit.maps.MapFragment`` message (see the module docstring).

    Raises:
        ValueError: two written elements share an id, or a point is out of the format's range.
    """
    S = lyft_schema()
    frame = shared_frame(hd.origin)
    T_frame_map = invert(T_ecef_enu(frame)) @ T_ecef_enu(hd.origin)
    fragment = S.MapFragment()
    used: set[int] = set()

    def element(id_: int):
        if id_ in used:
            raise ValueError(f"id {id_} is used by two map elements; the Lyft format needs unique ids")
        used.add(id_)
        el = fragment.elements.add()
        el.id.id = str(int(id_)).encode("utf-8")
        return el

    def put_points(tce, P) -> None:
        _set_frame(tce.geo_frame, frame)
        dx, dy, dz = centimetre_deltas(transform(T_frame_map, P))
        tce.points_x_deltas_cm.extend(dx)
        tce.points_y_deltas_cm.extend(dy)
        tce.points_z_deltas_cm.extend(dz)

    Geometry = S.TrafficControlElement.GeometryType
    for t in sorted(hd.traffic_lights.values(), key=lambda t: t.id):
        tce = element(t.id).element.traffic_control_element
        tce.traffic_light.SetInParent()
        put_points(tce, light_corners(t))
        tce.geometry_type = Geometry.Value("POLYGON")
    for r in sorted(hd.rules.values(), key=lambda r: r.id):
        if r.stop_line is None or r.stop_line in used:
            continue
        tce = element(r.stop_line).element.traffic_control_element
        tce.stop_line.SetInParent()
        for t in r.lights:
            tce.stop_line.primary_traffic_control_elements.add().id = str(t).encode("utf-8")
        put_points(tce, hd.lines[r.stop_line].points)
        tce.geometry_type = Geometry.Value("LINESTRING")

    Divider = S.Lane.Boundary.DividerType
    Access = S.AccessRestriction.Type
    for ll in sorted(hd.lanelets.values(), key=lambda ll: ll.id):
        if ll.subtype not in _LANE_SUBTYPES:
            continue
        lane = element(ll.id).element.lane
        _set_frame(lane.geo_frame, frame)
        for side, bound, line_id, inverted in (("left", lane.left_boundary, ll.left, ll.left_inverted),
                                               ("right", lane.right_boundary, ll.right, ll.right_inverted)):
            ls = hd.lines[line_id]
            P = ls.points[::-1] if inverted else ls.points
            dx, dy, dz = centimetre_deltas(transform(T_frame_map, P))
            bound.vertex_deltas_x_cm.extend(dx)
            bound.vertex_deltas_y_cm.extend(dy)
            bound.vertex_deltas_z_cm.extend(dz)
            bound.divider_type.append(Divider.Value(kind_divider(ls.type, ls.subtype, ls.attributes, side, inverted)))
        lane.access_restriction.type = Access.Value(
            {"bicycle_lane": "ONLY_BIKE", "bus_lane": "ONLY_BUS"}.get(ll.subtype, "NO_RESTRICTION"))
        for rid in ll.regulatory:
            r = hd.rules[rid]
            for c in list(r.lights) + ([r.stop_line] if r.stop_line is not None else []):
                lane.traffic_controls.add().id = str(c).encode("utf-8")
    return fragment


def write_lyft_semantic_map(hd: HdMap, path: str | os.PathLike, *, meta: bool = True) -> Path:
    """Write ``hd`` as ``path`` (a ``semantic_map.pb``) and, with ``meta``, ``meta.json`` beside
    it holding ``world_to_ecef`` of the map's frame. Written to temporary names and renamed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = to_fragment(hd).SerializeToString()
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    if meta:
        m = path.with_name(META_FILE)
        tmp = m.with_name(f".{m.name}.partial")
        tmp.write_text(json.dumps({"world_to_ecef": T_ecef_enu(hd.origin).tolist()}, indent=1) + "\n")
        os.replace(tmp, m)
    return path
