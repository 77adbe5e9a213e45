"""Argoverse 2 vector maps: a hand-built one in the documented schema, and a real one."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from sparseloc.cli import main
from sparseloc.errors import MapError
from sparseloc.maps import GeoOrigin, map_format, read_av2_map, read_map
from sparseloc.maps.av2_io import CITY_ORIGINS, mark_kind

AV2_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "av2"


def pts(xs, y, z=20.0):
    return [{"x": float(x), "y": float(y), "z": z} for x in xs]


def hand_built() -> dict:
    """Two eastbound vehicle lanes (y 0…3.5 and 3.5…7) over x 0…40, a bike lane south of them
    (y −1.5…0); the drivable area's south edge runs along the bike lane's right boundary for
    x ≤ 30 only (then it steps 3 m south), the north edge along the left lane's boundary."""
    xs = np.linspace(0, 40, 9)
    lane = lambda i, left, right, lm, rm, kind="VEHICLE": {   # noqa: E731
        "id": i, "is_intersection": False, "lane_type": kind,
        "left_lane_boundary": pts(xs, left), "right_lane_boundary": pts(xs, right),
        "left_lane_mark_type": lm, "right_lane_mark_type": rm,
        "successors": [], "predecessors": [], "left_neighbor_id": None, "right_neighbor_id": None,
        "centerline": pts(xs, 0.5 * (left + right), 0.0)}
    outline = ([{"x": 0.0, "y": -1.5, "z": 20.0}, {"x": 30.0, "y": -1.5, "z": 20.0},
                {"x": 30.0, "y": -4.5, "z": 20.0}, {"x": 40.0, "y": -4.5, "z": 20.0},
                {"x": 40.0, "y": 7.0, "z": 20.0}, {"x": 0.0, "y": 7.0, "z": 20.0}])
    return {
        "lane_segments": {
            "1": lane(1, 3.5, 0.0, "DASHED_WHITE", "SOLID_WHITE"),
            "2": lane(2, 7.0, 3.5, "NONE", "DASHED_WHITE"),
            "3": lane(3, 0.0, -1.5, "SOLID_WHITE", "NONE", "BIKE"),
        },
        "drivable_areas": {"9": {"id": 9, "area_boundary": outline}},
        "pedestrian_crossings": {"7": {"id": 7, "edge1": pts([5, 5], 0), "edge2": pts([8, 8], 0)}},
    }


def write(tmp_path, doc, name="log_map_archive_test.json"):
    p = tmp_path / name
    p.write_text(json.dumps(doc))
    return p


def test_hand_built_map(tmp_path):
    p = write(tmp_path, hand_built())
    hd, frame = read_map(p)
    assert map_format(p) == "av2" and frame.source == "extent"
    # lane 2's unpainted left boundary lies on the outline: a curb; lane 1's right one is paint
    assert {ll.id: ll.subtype for ll in hd.lanelets.values() if "part_of" not in ll.attributes} == {
        1: "road", 2: "road", 3: "bicycle_lane", 7: "crosswalk"}
    km = {k: round(v, 6) for k, v in hd.lane_border_length_by_kind().items()}
    assert km == {"curb": 40.0, "dashed": 40.0, "solid": 40.0}   # the shared dashed line once
    a, b = hd.lanelets[1], hd.lanelets[2]
    assert a.left == b.right and not a.left_inverted and not b.right_inverted
    assert hd.lines[hd.lanelets[2].left].type == "curbstone"
    # the bike lane's unpainted right boundary runs along the outline for 3/4 of it: a curb
    # (but a bicycle lane's bounds are no lane borders of the car's roads)
    assert hd.lines[hd.lanelets[3].right].type == "curbstone" and len(hd.lanelets) == 4
    # points are the city coordinates as they are (no city, no origin)
    np.testing.assert_allclose(hd.lines[a.right].points[:, 2], 20.0)


def test_mark_types():
    assert mark_kind("NONE").type == "virtual"
    assert (mark_kind("SOLID_YELLOW").subtype, dict(mark_kind("SOLID_YELLOW").tags)) == ("solid", {"color": "yellow"})
    assert mark_kind("DOUBLE_SOLID_WHITE").subtype == "solid_solid"
    assert mark_kind("DASH_SOLID_YELLOW").subtype == "dashed_solid"
    assert mark_kind("UNKNOWN").subtype == "unknown"


def test_city_frames(tmp_path):
    """Named city: its origin is the map's own; another origin moves the points as
    GeographicLib's LocalCartesian does (city coordinates read as the city origin's ENU)."""
    from lanelet2.core import BasicPoint3d
    from lanelet2.io import Origin
    from lanelet2.projection import LocalCartesianProjector

    p = write(tmp_path, hand_built(), "log_map_archive_abc____PIT_city_31785.json")
    hd, frame = read_map(p)
    assert frame.source == "map" and (hd.origin.lat, hd.origin.lon) == CITY_ORIGINS["PIT"]
    line = hd.lines[hd.lanelets[1].right].points
    np.testing.assert_allclose(line[:, :2], np.stack([np.linspace(0, 40, 9), np.zeros(9)], axis=1), atol=1e-9)
    other = GeoOrigin(CITY_ORIGINS["PIT"][0] + 0.01, CITY_ORIGINS["PIT"][1] + 0.01, 5.0)
    moved = read_av2_map(p, other)
    src = LocalCartesianProjector(Origin(*CITY_ORIGINS["PIT"], 0.0))
    dst = LocalCartesianProjector(Origin(other.lat, other.lon, other.alt))
    want = [(q.x, q.y, q.z) for q in (dst.forward(src.reverse(BasicPoint3d(*P))) for P in line)]
    np.testing.assert_allclose(moved.lines[moved.lanelets[1].right].points, want, atol=1e-6)
    # without the city, a given origin only names the frame: the points stay
    q = write(tmp_path, hand_built())
    said = []
    assert read_map(q, note=said.append)[0].origin == GeoOrigin(0.0, 0.0, 0.0) and "nominal origin" in said[0]
    same = read_av2_map(q, other)
    np.testing.assert_allclose(same.lines[same.lanelets[1].right].points, line, atol=1e-9)
    assert same.origin == other


@pytest.mark.skipif(not AV2_DIR.is_dir(), reason="the Argoverse 2 sample is not in ../shared/data/av2")
def test_real_argoverse2_map():
    path = next(AV2_DIR.glob("log_map_archive_*.json"))
    doc = json.loads(path.read_text())
    hd = read_av2_map(path)
    segs = doc["lane_segments"].values()
    vehicle = [s for s in segs if s["lane_type"] == "VEHICLE"]
    assert {i for i in hd.lanelets if "part_of" not in hd.lanelets[i].attributes} >= {int(s["id"]) for s in segs}
    assert sum(ll.attributes.get("part_of") is None for ll in hd.road_lanelets) == len(vehicle)
    # painted length of the vehicle lanes' boundaries, each once, straight from the JSON: a
    # boundary is painted when any lane that has it (a bike lane beside, too) marks paint there
    def key(P):
        k = tuple(map(tuple, np.round(P, 3)))
        return min(k, k[::-1])
    painted_at, used = {}, set()
    for s in segs:
        for side in ("left", "right"):
            P = np.array([[p["x"], p["y"], p["z"]] for p in s[f"{side}_lane_boundary"]])
            k = key(P)
            painted_at[k] = painted_at.get(k, False) or s[f"{side}_lane_mark_type"] != "NONE"
            if s["lane_type"] == "VEHICLE":
                used.add(k)
    painted = sum(float(np.linalg.norm(np.diff(np.array(k), axis=0), axis=1).sum()) for k in used if painted_at[k])
    km = hd.lane_border_length_by_kind()
    assert sum(v for k, v in km.items() if k != "curb") == pytest.approx(painted, abs=1e-6)
    assert km["curb"] > 100.0      # unpainted boundaries along the drivable area's edge
    assert not hd.traffic_lights


def test_cli_map_info_for_an_av2_map(tmp_path):
    p = write(tmp_path, hand_built())
    r = CliRunner().invoke(main, ["map-info", str(p), "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["road_lanelets"] == 2 and s["lane_border_km"] == {"curb": 0.04, "dashed": 0.04, "solid": 0.04}
    assert set(s) == {"lanelets", "road_lanelets", "lane_border_km", "lane_border_km_total", "traffic_lights",
                      "lanelets_missing_bounds", "extent_m", "origin"}
    r = CliRunner().invoke(main, ["map-info", str(p)])
    assert r.exit_code == 0 and "Argoverse 2" in r.output


def _bad(tmp_path, case):
    doc = hand_built()
    if case == "no_lane_segments":
        del doc["lane_segments"]
    elif case == "nan":
        doc["lane_segments"]["2"]["left_lane_boundary"][3]["y"] = float("nan")
    elif case == "not_number":
        doc["lane_segments"]["1"]["right_lane_boundary"][0]["x"] = "east"
    elif case == "no_boundary":
        del doc["lane_segments"]["1"]["right_lane_boundary"]
    elif case == "no_road":
        for s in doc["lane_segments"].values():
            s["lane_type"] = "BIKE"
    p = tmp_path / f"log_map_archive_{case}.json"
    text = json.dumps(doc)     # writes NaN as the bare NaN token, as json does
    if case == "truncated":
        text = text[: len(text) // 2]
    elif case == "empty":
        text = ""
    p.write_text(text)
    return p


@pytest.mark.parametrize("case, expected", [
    ("no_lane_segments", "has no lane_segments: not an Argoverse 2 vector map"),
    ("nan", "lane segment 2: left_lane_boundary: point 3 ([15.0, nan, 20.0]) is not finite"),
    ("not_number", "lane segment 1: right_lane_boundary: a point is not {x, y, z} numbers"),
    ("no_boundary", "lane segment 1: right_lane_boundary: expected a list"),
    ("truncated", "malformed or truncated JSON at line 1"),
    ("empty", "file is empty"),
    ("no_road", "map has no vehicle lanes"),
])
def test_bad_av2_maps_give_one_line_and_status_2(tmp_path, case, expected):
    path = _bad(tmp_path, case)
    with pytest.raises(MapError, match=re.escape(expected)) as exc:
        read_map(path)
    assert str(path) in str(exc.value)
    r = CliRunner().invoke(main, ["map-info", str(path)])
    assert r.exit_code == 2
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], r.output
    assert "Traceback" not in r.output
