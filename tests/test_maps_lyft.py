"""The Lyft Level 5 semantic map: sparseloc's writer → l5kit's own generated classes → the reader."""

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from sparseloc.cli import main
from sparseloc.errors import MapError
from sparseloc.maps import GeoOrigin, map_format, read_lanelet2, read_map, write_lanelet2
from sparseloc.maps.lyft_io import divider_kind, kind_divider, lyft_schema, read_lyft_semantic_map
from sparseloc.sim.lyft_map import write_lyft_semantic_map

from conftest import ORIGIN, build_fixture_map

pytestmark = pytest.mark.skipif(importlib.util.find_spec("l5kit") is None, reason="l5kit is not installed (make install)")

# l5kit's generated module needs protobuf ≤ 3.20 or the pure-Python runtime: decode with it in
# a child process, straight from l5kit's file (l5kit.data's __init__ pulls in zarr and torch).
L5KIT_DUMP = r"""
import importlib.util, json, sys
from pathlib import Path
root = Path(importlib.util.find_spec("l5kit").submodule_search_locations[0])
spec = importlib.util.spec_from_file_location("road_network_pb2", root / "data/proto/road_network_pb2.py")
pb = importlib.util.module_from_spec(spec); spec.loader.exec_module(pb)
mf = pb.MapFragment(); mf.ParseFromString(Path(sys.argv[1]).read_bytes())
D = pb.Lane.Boundary.DividerType
out = []
for el in mf.elements:
    e = {"id": el.id.id.decode(), "kind": el.element.WhichOneof("element")}
    if e["kind"] == "lane":
        ln = el.element.lane
        e["frame"] = [ln.geo_frame.origin.lat_e7, ln.geo_frame.origin.lng_e7]
        for side, b in (("left", ln.left_boundary), ("right", ln.right_boundary)):
            e[side] = [list(b.vertex_deltas_x_cm), list(b.vertex_deltas_y_cm), list(b.vertex_deltas_z_cm)]
            e[side + "_type"] = [D.Name(t) for t in b.divider_type]
        e["controls"] = [c.id.decode() for c in ln.traffic_controls]
    else:
        t = el.element.traffic_control_element
        e["type"] = t.WhichOneof("Type")
        e["frame"] = [t.geo_frame.origin.lat_e7, t.geo_frame.origin.lng_e7]
        e["points"] = [list(t.points_x_deltas_cm), list(t.points_y_deltas_cm), list(t.points_z_deltas_cm)]
    out.append(e)
print(json.dumps(out))
"""


def l5kit_decode(path: Path) -> dict:
    env = dict(os.environ, PROTOCOL_BUFFERS_PYTHON_IMPLEMENTATION="python")
    r = subprocess.run([sys.executable, "-c", L5KIT_DUMP, str(path)], capture_output=True, text=True,
                       env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    return {e["id"]: e for e in json.loads(r.stdout)}


def lanelet2_enu(deltas, frame_e7, origin: GeoOrigin) -> np.ndarray:
    """l5kit's unpacking (cumulative cm about the frame origin at height 0) done independently:
    GeographicLib's LocalCartesian (through lanelet2) from the frame to ``origin``."""
    from lanelet2.core import BasicPoint3d
    from lanelet2.io import Origin
    from lanelet2.projection import LocalCartesianProjector

    src = LocalCartesianProjector(Origin(frame_e7[0] / 1e7, frame_e7[1] / 1e7, 0.0))
    dst = LocalCartesianProjector(Origin(origin.lat, origin.lon, origin.alt))
    P = np.cumsum(np.array(deltas, dtype=float).T, axis=0) / 100.0
    out = []
    for x, y, z in P:
        g = src.reverse(BasicPoint3d(x, y, z))
        q = dst.forward(g)
        out.append((q.x, q.y, q.z))
    return np.array(out)


@pytest.fixture
def lyft_pb(tmp_path):
    return write_lyft_semantic_map(build_fixture_map(), tmp_path / "semantic_map.pb")


def test_writer_gives_what_l5kit_reads(lyft_pb):
    hd = build_fixture_map()
    els = l5kit_decode(lyft_pb)
    # lanes 100 and 101, light 20, stop line 14; the crosswalk is not a Lyft lane
    assert {k: e["kind"] for k, e in els.items()} == {
        "20": "traffic_control_element", "14": "traffic_control_element", "100": "lane", "101": "lane"}
    assert els["20"]["type"] == "traffic_light" and els["14"]["type"] == "stop_line"
    assert els["100"]["controls"] == ["20", "14"] and els["101"]["controls"] == []
    assert els["100"]["left_type"] == ["SINGLE_WHITE_DASHED"] and els["100"]["right_type"] == ["CURB"]
    assert els["101"]["left_type"] == ["SINGLE_WHITE_DASHED"] and els["101"]["right_type"] == ["CURB"]
    # the bounds, in driving direction, to the centimetre grid of the element's frame
    for lane, side, line, inverted in ((100, "left", 11, False), (100, "right", 10, False),
                                       (101, "left", 11, True), (101, "right", 12, True)):
        e = els[str(lane)]
        P = lanelet2_enu(e[side], e["frame"], ORIGIN)
        want = hd.lines[line].points[::-1] if inverted else hd.lines[line].points
        assert P.shape == want.shape
        np.testing.assert_allclose(P, want, atol=0.0087)   # ≤ 5 mm per axis
    corners = lanelet2_enu(els["20"]["points"], els["20"]["frame"], ORIGIN)
    np.testing.assert_allclose(corners.mean(axis=0), hd.traffic_lights[20].center, atol=0.005)


def test_reader_matches_the_independent_decoding(lyft_pb):
    els = l5kit_decode(lyft_pb)
    hd = read_lyft_semantic_map(lyft_pb, ORIGIN)
    for lane in (100, 101):
        ll = hd.lanelets[lane]
        for side, line, inv in (("left", ll.left, ll.left_inverted), ("right", ll.right, ll.right_inverted)):
            e = els[str(lane)]
            P = hd.lines[line].points
            np.testing.assert_allclose(P[::-1] if inv else P, lanelet2_enu(e[side], e["frame"], ORIGIN), atol=1e-6)
    # another origin: the same points, moved as GeographicLib moves them
    other = GeoOrigin(ORIGIN.lat + 0.002, ORIGIN.lon - 0.003, 80.0)
    moved = read_lyft_semantic_map(lyft_pb, other)
    e = els["100"]
    np.testing.assert_allclose(moved.lines[moved.lanelets[100].right].points,
                               lanelet2_enu(e["right"], e["frame"], other), atol=1e-6)
    assert abs(moved.lines[moved.lanelets[100].right].points[0, 1] - (-3.5 - 0.002 * 111_200)) < 300


def test_reader_structure_and_light(lyft_pb):
    hd = read_lyft_semantic_map(lyft_pb, ORIGIN)
    src = build_fixture_map()
    assert sorted(hd.lanelets) == [100, 101] and len(hd.road_lanelets) == 2
    # the shared centre line is one line, the second lane runs against it
    a, b = hd.lanelets[100], hd.lanelets[101]
    assert a.left == b.left and not a.left_inverted and b.left_inverted
    assert [ls.kind for ls in hd.lane_borders].count("dashed") == 1
    assert sorted(ls.kind for ls in hd.lane_borders) == ["curb", "curb", "dashed"]   # road_border → CURB
    km = hd.lane_border_length_by_kind()
    want = src.lane_border_length_by_kind()
    assert km["curb"] == pytest.approx(want["curb"] + want["road_border"], abs=0.05)
    t, s = hd.traffic_lights[20], src.traffic_lights[20]
    np.testing.assert_allclose(t.center, s.center, atol=0.01)
    np.testing.assert_allclose(t.facing, s.facing, atol=0.03)
    assert t.width == pytest.approx(s.width, abs=0.015) and t.height == pytest.approx(s.height, abs=0.015)
    (rule,) = hd.rules.values()
    assert a.regulatory == (rule.id,) and rule.lights == (20,) and rule.stop_line == 14
    np.testing.assert_allclose(hd.lines[14].points, src.lines[14].points, atol=0.0087)


def test_frames_meta_json_origin_and_extent(lyft_pb, tmp_path):
    hd, frame = read_map(lyft_pb)
    assert frame.source == "map" and map_format(lyft_pb) == "lyft"
    assert abs(hd.origin.lat - ORIGIN.lat) < 1e-9 and abs(hd.origin.alt - ORIGIN.alt) < 1e-6
    meta = json.loads((lyft_pb.parent / "meta.json").read_text())
    T = np.array(meta["world_to_ecef"])
    lat, lon = np.radians(ORIGIN.lat), np.radians(ORIGIN.lon)
    np.testing.assert_allclose(T[:3, 2], [np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], atol=1e-12)
    a, b = 6378137.0, 6356752.314245     # WGS84: the geocentric radius at latitude lat, + alt
    radius = np.sqrt(((a * a * np.cos(lat)) ** 2 + (b * b * np.sin(lat)) ** 2)
                     / ((a * np.cos(lat)) ** 2 + (b * np.sin(lat)) ** 2))
    assert np.linalg.norm(T[:3, 3]) == pytest.approx(radius + ORIGIN.alt, abs=0.05)
    assert read_map(lyft_pb, sequence_origin=ORIGIN)[1].source == "sequence"
    alone = tmp_path / "a" / "b" / "semantic_map.pb"      # no meta.json beside it or one up
    alone.parent.mkdir(parents=True)
    alone.write_bytes(lyft_pb.read_bytes())
    said = []
    hd2, frame2 = read_map(alone, note=said.append)
    assert frame2.source == "extent" and said and "centre of its extent" in said[0]
    # about another origin the geometry is the same up to a rigid motion: lengths agree
    assert hd2.lane_border_length_by_kind() == pytest.approx(hd.lane_border_length_by_kind(), abs=1e-6)


def test_round_trip_is_stable_and_lanelet2_holds_it(lyft_pb, tmp_path):
    once = read_lyft_semantic_map(lyft_pb, ORIGIN)
    twice = read_lyft_semantic_map(write_lyft_semantic_map(once, tmp_path / "again" / "semantic_map.pb"), ORIGIN)
    assert twice == once
    assert read_lanelet2(write_lanelet2(once, tmp_path / "once.osm"), ORIGIN) == once


def test_divider_types_round_trip():
    S = lyft_schema()
    for name in S.Lane.Boundary.DividerType.keys():
        for side in ("left", "right"):
            k = divider_kind(name, side)
            back = kind_divider(k.type, k.subtype, dict(k.tags), side, False)
            assert back == name, (name, side, k)


def test_cli_map_info_for_a_lyft_map(lyft_pb):
    r = CliRunner().invoke(main, ["map-info", str(lyft_pb), "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    osm = CliRunner().invoke(main, ["map-info", str(write_lanelet2(build_fixture_map(), lyft_pb.with_name("f.osm"))),
                                    "--json", "--origin", str(ORIGIN.lat), str(ORIGIN.lon)])
    assert set(s) == set(json.loads(osm.stdout))     # the keys do not depend on the format
    assert s["road_lanelets"] == 2 and s["traffic_lights"] == 1
    r = CliRunner().invoke(main, ["map-info", str(lyft_pb)])
    assert r.exit_code == 0 and "Lyft Level 5" in r.output and "curb" in r.output


def _bad(tmp_path, lyft_pb, case):
    data = lyft_pb.read_bytes()
    p = tmp_path / "bad" / "semantic_map.pb"
    p.parent.mkdir(exist_ok=True)
    if case == "truncated":
        p.write_bytes(data[: len(data) // 2 + 1])
    elif case == "empty":
        p.write_bytes(b"")
    elif case == "no_lanes":
        S = lyft_schema()
        mf = S.MapFragment.FromString(data)
        keep = [e for e in mf.elements if e.element.WhichOneof("element") != "lane"]
        del mf.elements[:]
        mf.elements.extend(keep)
        p.write_bytes(mf.SerializeToString())
    elif case == "bad_frame":
        S = lyft_schema()
        mf = S.MapFragment.FromString(data)
        for e in mf.elements:
            if e.id.id == b"101":
                e.element.lane.geo_frame.origin.lat_e7 = 2_000_000_000      # 200°
        p.write_bytes(mf.SerializeToString())
    elif case == "bad_meta":
        p.write_bytes(data)
        p.with_name("meta.json").write_text(json.dumps({"world_to_ecef": [[1, 2], [3, float("nan")]]}))
    return p


@pytest.mark.parametrize("case, expected", [
    ("truncated", "truncated or not a Lyft semantic map"),
    ("empty", "file is empty"),
    ("no_lanes", "holds no lanes"),
    ("bad_frame", "element '101' (lane): geo_frame origin lat 200"),
    ("bad_meta", "world_to_ecef is not a finite 4x4"),
])
def test_bad_lyft_maps_give_one_line_and_status_2(tmp_path, lyft_pb, case, expected):
    path = _bad(tmp_path, lyft_pb, case)
    with pytest.raises(MapError, match=re.escape(expected)) as exc:
        read_map(path)
    assert str(path.parent) in str(exc.value)
    r = CliRunner().invoke(main, ["map-info", str(path)])
    assert r.exit_code == 2
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], r.output
    assert "Traceback" not in r.output
