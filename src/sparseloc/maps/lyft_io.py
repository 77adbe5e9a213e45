"""Read the Lyft Level 5 semantic map (``semantic_map.pb``), the map the paper localizes in.

The file is a ``l5kit.maps.MapFragment`` protobuf (schema: ``l5kit.data.proto.road_network_pb2``).
Its geometry follows l5kit's conventions (``l5kit.data.map_api``): every element has a
``geo_frame`` whose origin is ``lat_e7`` / ``lng_e7`` (degrees × 1e7) at height 0 on the WGS84
ellipsoid; its points are cumulative ENU deltas in centimetres from that origin
(``vertex_deltas_*_cm`` of a lane boundary, ``points_*_deltas_cm`` of a traffic-control
element). l5kit maps them ENU → ECEF → its "world" frame with ``inv(world_to_ecef)`` from the
dataset's ``meta.json``; sparseloc reads them into the local ENU frame of the origin chosen by
:func:`~sparseloc.maps.frame.choose_map_frame`, where the map's own origin is that world frame
(a ``meta.json`` beside the file or one folder up), which is then used exactly as l5kit does.

What is read: lanes → lanelets (their boundaries, shared between neighbouring lanes, are lane
borders of the boundary's ``divider_type``; a lane whose type changes along a boundary, at
``type_change_point_cm``, becomes one lanelet per stretch); traffic-control elements with
``traffic_light`` → traffic lights (box from their points: position, facing, width, height),
``stop_line`` → stop lines; a lane's ``traffic_controls`` → its traffic-light rule.

The generated ``road_network_pb2`` module is written for protobuf ≤ 3.20 and does not import
under newer protobuf runtimes (nor does ``l5kit.data``, which pulls in zarr and torch); its
serialized schema is loaded into protobuf's own message classes instead (:func:`lyft_schema`).
"""

from __future__ import annotations

import ast
import functools
import json
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from ..errors import MapError
from .frame import MapFrame, choose_map_frame
from .geodesy import T_ecef_enu, geodetic_centre, invert, origin_of, transform
from .lanes import VIRTUAL, LaneMapBuilder, LineKind, arc_length, runs_from_distances
from .model import DEFAULT_LIGHT_HEIGHT, GeoOrigin, HdMap, Lanelet, TrafficLight, TrafficLightRule, line_normal

META_FILE = "meta.json"
MAX_EXTENT_M = 1e6         # m: a point this far from the origin is an error, not a city
DEFAULT_LIGHT_WIDTH = 0.35  # m, for a light given as one point

# divider type → kind, for a boundary on the lane's left (near = its right side) and on its right
_COLOR = {"YELLOW": (("color", "yellow"),), "WHITE": ()}


def divider_kind(name: str, side: str) -> LineKind:
    """The :class:`LineKind` of a Lyft ``Lane.Boundary.DividerType`` name on the lane's ``side``
    ('left' or 'right'; the line runs in the lane's direction). ``NONE``: no paint (virtual);
    ``UNKNOWN``: a border whose marking the map does not say (``line_thin`` / ``unknown``)."""
    if name == "NONE":
        return VIRTUAL
    if name.startswith("CURB"):
        color = name[5:].lower()
        return LineKind("curbstone", "high", (("color", color),) if color else ())
    parts = name.split("_")
    if parts[0] == "SINGLE":
        return LineKind("line_thin", parts[2].lower(), _COLOR[parts[1]])
    if name in ("DOUBLE_YELLOW_SOLID", "DOUBLE_WHITE_SOLID"):
        return LineKind("line_thin", "solid_solid", _COLOR[parts[1]])
    if name.startswith("DOUBLE_YELLOW_") and "_FAR_" in name:
        far, near = ("solid", "dashed") if "SOLID_FAR" in name else ("dashed", "solid")
        # Lanelet2's double subtypes read left part first, along the line's direction
        left_part, right_part = (far, near) if side == "left" else (near, far)
        return LineKind("line_thin", f"{left_part}_{right_part}", _COLOR["YELLOW"])
    return LineKind("line_thin", "unknown")


def kind_divider(line_type: str, subtype: str, attributes, side: str, inverted: bool) -> str:
    """The Lyft divider type name that best holds a Lanelet2 line (the inverse of
    :func:`divider_kind` on what it returns; road borders, barriers become ``CURB``)."""
    color = str(dict(attributes).get("color", "white")).upper()
    if line_type == "curbstone":
        return {"RED": "CURB_RED", "YELLOW": "CURB_YELLOW"}.get(color, "CURB")
    if line_type in ("road_border", "guard_rail", "wall", "fence"):
        return "CURB"
    if line_type not in ("line_thin", "line_thick"):
        return "NONE"
    color = "YELLOW" if color == "YELLOW" else "WHITE"
    if subtype in ("solid_dashed", "dashed_solid"):
        left_part, right_part = subtype.split("_")
        if inverted:
            left_part, right_part = right_part, left_part
        far, near = (left_part, right_part) if side == "left" else (right_part, left_part)
        if far != near:
            return f"DOUBLE_YELLOW_{far.upper()}_FAR_{near.upper()}_NEAR"
    if subtype in ("solid_solid", "dashed_dashed", "solid_dashed", "dashed_solid"):
        return f"DOUBLE_{color}_SOLID"
    if subtype == "unknown":
        return "UNKNOWN"
    return f"SINGLE_{color}_{'DASHED' if subtype == 'dashed' else 'SOLID'}"


# ----------------------------------------------------------------------------- the schema

def _l5kit_schema_bytes() -> bytes:
    import importlib.util

    from google.protobuf import descriptor_pb2

    spec = importlib.util.find_spec("l5kit")   # finds the package without importing it
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("the l5kit package is not installed (pip install --no-deps l5kit==1.5.0)")
    src = Path(list(spec.submodule_search_locations)[0]) / "data" / "proto" / "road_network_pb2.py"
    tree = ast.parse(src.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, bytes) and len(node.value) > 100:
            try:
                fd = descriptor_pb2.FileDescriptorProto.FromString(node.value)
            except Exception:
                continue
            if fd.name == "road_network.proto":
                return node.value
    raise ImportError(f"{src} holds no road_network.proto schema")


@functools.lru_cache(maxsize=1)
def lyft_schema() -> SimpleNamespace:
    """Message classes of ``l5kit.maps`` (``MapFragment``, ``MapElement``, ``Lane``,
    ``TrafficControlElement``, ``GeoFrame``, ``GlobalId``), built by protobuf from the schema
    serialized in l5kit's generated ``road_network_pb2`` (in a private descriptor pool).

    Raises:
        ImportError: l5kit is not installed.
    """
    from google.protobuf import descriptor_pb2, descriptor_pool, empty_pb2, message_factory

    pool = descriptor_pool.DescriptorPool()
    for dep in (descriptor_pb2, empty_pb2):
        pool.AddSerializedFile(dep.DESCRIPTOR.serialized_pb)
    pool.AddSerializedFile(_l5kit_schema_bytes())
    names = ("MapFragment", "MapElement", "Lane", "TrafficControlElement", "GeoFrame", "GlobalId",
             "AccessRestriction")
    return SimpleNamespace(**{n: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"l5kit.maps.{n}"))
                              for n in names})


def _schema_for(path: Path) -> SimpleNamespace:
    try:
        return lyft_schema()
    except ImportError as e:
        raise MapError(path, f"reading a Lyft semantic map needs l5kit's schema: {e}") from None


# ----------------------------------------------------------------------------- geometry

def frame_origin(geo_frame) -> GeoOrigin:
    """The origin of an element's ``geo_frame`` (height 0, as l5kit takes it)."""
    return GeoOrigin(geo_frame.origin.lat_e7 / 1e7, geo_frame.origin.lng_e7 / 1e7, 0.0)


def deltas_to_ecef(dx, dy, dz, geo_frame) -> np.ndarray:
    """(M,3) ECEF points of cumulative ENU deltas in cm about ``geo_frame`` (l5kit's
    ``unpack_deltas_cm`` before its world transform). ``dz`` may be empty (height 0)."""
    n = len(dx)
    if len(dy) != n or len(dz) not in (0, n):
        raise ValueError(f"x, y, z deltas differ in length ({len(dx)}, {len(dy)}, {len(dz)})")
    o = frame_origin(geo_frame)
    if not (abs(o.lat) <= 90 and abs(o.lon) <= 180) or (n and not geo_frame.HasField("origin")):
        raise ValueError(f"geo_frame origin lat {o.lat}, lon {o.lon} is out of range or missing")
    enu = np.zeros((n, 3))
    enu[:, 0] = np.cumsum(np.asarray(dx, dtype=float)) / 100.0
    enu[:, 1] = np.cumsum(np.asarray(dy, dtype=float)) / 100.0
    if len(dz):
        enu[:, 2] = np.cumsum(np.asarray(dz, dtype=float)) / 100.0
    return transform(T_ecef_enu(o), enu)


def read_world_to_ecef(map_path: Path) -> tuple[np.ndarray, Path] | None:
    """The dataset's ``world_to_ecef`` (4,4) from a ``meta.json`` beside the map or one folder
    up (l5kit's layout), with its path; None without one. Raises MapError for a bad one."""
    for meta in (map_path.parent / META_FILE, map_path.parent.parent / META_FILE):
        if not meta.is_file():
            continue
        try:
            doc = json.loads(meta.read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            raise MapError(meta, f"cannot read it as JSON ({e})") from None
        if not isinstance(doc, dict) or "world_to_ecef" not in doc:
            continue
        try:
            T = np.array(doc["world_to_ecef"], dtype=float)
        except (TypeError, ValueError):
            T = np.zeros(0)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or \
                not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5):
            raise MapError(meta, "world_to_ecef is not a finite 4x4 rigid transform")
        return T, meta
    return None


def light_box(id_: int, P: np.ndarray, facing_hint: np.ndarray | None) -> TrafficLight:
    """A traffic light from the points (M,3) of its element, in the local frame.

    The face is the vertical plane through the points: facing is the normal of the line from
    the first to the second distinct point (the side a driver sees, as for Lanelet2's light
    line strings), flipped to face ``facing_hint`` (the opposite of a controlled lane's
    direction) when they disagree; width and height are the points' extent along the face and
    up (a single point: :data:`DEFAULT_LIGHT_WIDTH` × :data:`DEFAULT_LIGHT_HEIGHT`).
    """
    xy = P[:, :2] - P[:1, :2]
    far = np.linalg.norm(xy, axis=1)
    if far.max() > 0.05:
        k = int(np.argmax(far > 0.05))
        facing = line_normal(np.stack([P[0], P[k]]))
    elif facing_hint is not None and np.linalg.norm(facing_hint[:2]) > 0:
        facing = np.array([facing_hint[0], facing_hint[1], 0.0])
    else:
        facing = np.array([1.0, 0.0, 0.0])
    if facing_hint is not None and float(np.dot(facing[:2], facing_hint[:2])) < 0:
        facing = -facing
    facing = facing / np.linalg.norm(facing)
    d = np.array([-facing[1], facing[0]])          # left → right, as TrafficLight.from_box
    along, across = P[:, :2] @ d, P[:, :2] @ facing[:2]
    width = float(np.ptp(along)) if np.ptp(along) > 0.05 else DEFAULT_LIGHT_WIDTH
    height = float(np.ptp(P[:, 2])) if np.ptp(P[:, 2]) > 0.05 else DEFAULT_LIGHT_HEIGHT
    mid_a, mid_c = 0.5 * (along.min() + along.max()), 0.5 * (across.min() + across.max())
    centre_xy = mid_a * d + mid_c * facing[:2]
    centre_z = 0.5 * (P[:, 2].min() + P[:, 2].max())
    return TrafficLight.from_box(id_, [centre_xy[0], centre_xy[1], centre_z], width, height, facing)


# ----------------------------------------------------------------------------- reading

def _element_id(el) -> str:
    return el.id.id.decode("utf-8", errors="replace")


def _numeric_ids(elements) -> dict[str, int]:
    """Element ids that are decimal integers (as sparseloc writes them) → those integers."""
    out = {}
    for el in elements:
        s = _element_id(el)
        if s.isdigit() and 0 < int(s) < 2 ** 62:
            out[s] = int(s)
    return out


def _parse(path: Path, schema) -> list:
    if not path.exists():
        raise MapError(path, "file not found")
    if path.is_dir():
        raise MapError(path, "is a directory, not a Lyft semantic_map.pb")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise MapError(path, f"cannot read ({e.strerror or e})") from None
    if not data:
        raise MapError(path, "file is empty")
    from google.protobuf.message import DecodeError

    try:
        fragment = schema.MapFragment.FromString(data)
    except (DecodeError, RuntimeError, ValueError) as e:
        raise MapError(path, f"truncated or not a Lyft semantic map (protobuf: {str(e).splitlines()[0]})") from None
    if not len(fragment.elements):
        raise MapError(path, "holds no map elements (not a Lyft semantic map?)")
    return list(fragment.elements)


def read_lyft_frame(path: str | os.PathLike, origin: GeoOrigin | None = None,
                    sequence_origin: GeoOrigin | None = None, *, require_road: bool = True,
                    note=None) -> tuple[HdMap, MapFrame]:
    """Load a Lyft semantic map in the frame of :func:`~sparseloc.maps.frame.choose_map_frame`
    (the map's own origin: its dataset's ``meta.json``); as :func:`sparseloc.maps.read_map`.

    Raises:
        MapError: one line naming the file and what is wrong (not found, empty, truncated or
            not a MapFragment, an element with out-of-range or inconsistent geometry, a point
            absurdly far from the origin, no road lane).
    """
    path = Path(path)
    schema = _schema_for(path)
    elements = _parse(path, schema)
    meta = read_world_to_ecef(path)
    own = origin_of(meta[0]) if meta else None
    frame = choose_map_frame(origin, sequence_origin, own)

    # every element's points in ECEF first (the extent fallback needs them all)
    lanes, tces = [], []
    for el in elements:
        eid = _element_id(el)
        kind = el.element.WhichOneof("element")
        try:
            if kind == "lane":
                ln = el.element.lane
                pts = [deltas_to_ecef(b.vertex_deltas_x_cm, b.vertex_deltas_y_cm, b.vertex_deltas_z_cm, ln.geo_frame)
                       for b in (ln.left_boundary, ln.right_boundary)]
                lanes.append((eid, ln, pts))
            elif kind == "traffic_control_element":
                tce = el.element.traffic_control_element
                which = tce.WhichOneof("Type")
                if which in ("traffic_light", "stop_line"):
                    tces.append((eid, which, tce, deltas_to_ecef(tce.points_x_deltas_cm, tce.points_y_deltas_cm,
                                                                 tce.points_z_deltas_cm, tce.geo_frame)))
        except ValueError as e:
            raise MapError(path, f"element {eid!r} ({kind}): {e}") from None
    if not lanes:
        raise MapError(path, "holds no lanes")

    if frame.source == "map":
        T_frame_ecef = np.linalg.inv(meta[0])          # exactly l5kit's ecef_to_world
        frame_origin_ = own
    else:
        if frame.origin is None:
            P = np.concatenate([p for _, _, pts in lanes for p in pts if len(p)] or [np.zeros((0, 3))])
            if not len(P):
                raise MapError(path, "its lanes have no points")
            frame = MapFrame(geodetic_centre(P), "extent")
        T_frame_ecef = invert(T_ecef_enu(frame.origin))
        frame_origin_ = frame.origin
    frame = MapFrame(frame_origin_, frame.source)

    def local(P: np.ndarray, what: str) -> np.ndarray:
        Q = transform(T_frame_ecef, P)
        if len(Q) and not np.all(np.isfinite(Q) & (np.abs(Q) <= MAX_EXTENT_M)):
            raise MapError(path, f"{what}: a point lies more than {MAX_EXTENT_M / 1000:.0f} km from the "
                                 "map's origin (or is not finite)")
        return Q

    numeric = _numeric_ids(elements)
    b = LaneMapBuilder(reserved=set(numeric.values()))
    ids: dict[str, int] = {}

    def id_of(eid: str) -> int:
        if eid not in ids:
            ids[eid] = numeric.get(eid) or b.new_id()
        return ids[eid]

    Divider = schema.Lane.Boundary.DividerType
    # traffic-control elements: lights and stop lines
    light_pts: dict[int, np.ndarray] = {}
    stop_lines: dict[int, int] = {}          # element id → line id
    for eid, which, tce, P in tces:
        Q = local(P, f"element {eid!r}")
        if not len(Q):
            continue
        if which == "traffic_light":
            light_pts[id_of(eid)] = Q
        elif len(Q) >= 2:
            stop_lines[id_of(eid)] = b.free_line(Q, LineKind("stop_line"), id_of(eid))

    # lanes; a light's facing follows the first lane it controls
    facing_hint: dict[int, np.ndarray] = {}
    rule_of: dict[tuple[tuple[int, ...], int | None], int] = {}
    Access = schema.AccessRestriction.Type
    for eid, ln, (Pl, Pr) in lanes:
        lane_id = id_of(eid)
        left, right = local(Pl, f"lane {eid!r}"), local(Pr, f"lane {eid!r}")
        controls = [ids.get(c.id.decode("utf-8", errors="replace")) for c in ln.traffic_controls]
        lights = tuple(sorted({c for c in controls if c in light_pts}))
        stops = [c for c in controls if c in stop_lines]
        regulatory: tuple[int, ...] = ()
        if lights:
            key = (lights, stop_lines[stops[0]] if stops else None)
            if key not in rule_of:
                rule_of[key] = b.new_id()
                b.rules[rule_of[key]] = TrafficLightRule(rule_of[key], lights, key[1])
            regulatory = (rule_of[key],)
            centre = 0.5 * (left + right)[-2:] if min(len(left), len(right)) >= 2 and len(left) == len(right) else None
            if centre is None and len(left) >= 2:
                centre = left[-2:]
            if centre is not None:
                for t in lights:
                    facing_hint.setdefault(t, -(centre[-1] - centre[-2]))
        access = Access.Name(ln.access_restriction.type) if ln.HasField("access_restriction") else "UNKNOWN"
        subtype = {"ONLY_BIKE": "bicycle_lane", "ONLY_BUS": "bus_lane"}.get(access, "road")
        attrs = {} if eid in numeric else {"lyft_id": eid}
        if len(left) < 2 or len(right) < 2:
            lid_l, lid_r = b.free_line(left if len(left) >= 2 else np.zeros((0, 3)), VIRTUAL), \
                b.free_line(right if len(right) >= 2 else np.zeros((0, 3)), VIRTUAL)
            b.lanelets[lane_id] = Lanelet(lane_id, lid_l, lid_r, subtype, regulatory=regulatory, attributes=attrs)
            continue
        runs = []
        for side, bd, P in (("left", ln.left_boundary, left), ("right", ln.right_boundary, right)):
            kinds = [divider_kind(Divider.Name(t), side) for t in bd.divider_type]
            if not kinds:
                kinds = [divider_kind("UNKNOWN", side)]
            runs.append(runs_from_distances(float(arc_length(P)[-1]), kinds,
                                            [c / 100.0 for c in bd.type_change_point_cm]))
        b.add_lane(lane_id, left, runs[0], right, runs[1], subtype, regulatory, attrs)

    for tid, Q in light_pts.items():
        b.lights[tid] = light_box(tid, Q, facing_hint.get(tid))
    hd = b.build(frame.origin)
    if require_road and not hd.road_lanelets:
        raise MapError(path, f"map has no road lanes (it has {len(hd.lanelets)} lanes of other kinds)")
    if note is not None and frame.note(path):
        note(frame.note(path))
    return hd, frame


def read_lyft_semantic_map(path: str | os.PathLike, origin: GeoOrigin | None = None, *,
                           require_road: bool = True) -> HdMap:
    """A Lyft Level 5 ``semantic_map.pb`` as an :class:`HdMap` about ``origin`` (default: the
    world frame of its ``meta.json``, else the centre of its extent); see :func:`read_lyft_frame`."""
    return read_lyft_frame(path, origin, require_road=require_road)[0]
