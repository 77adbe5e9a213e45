import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from click.testing import CliRunner

from sparseloc.cli import main
from sparseloc.errors import MapError
from sparseloc.maps import map_summary, read_lanelet2, write_lanelet2

from conftest import ORIGIN, build_fixture_map


def test_round_trip_is_the_same_map(fixture_map, fixture_osm):
    back = read_lanelet2(fixture_osm, ORIGIN)
    assert back == fixture_map
    # and once more through a second file
    again = read_lanelet2(write_lanelet2(back, fixture_osm.with_name("again.osm")), ORIGIN)
    assert again == fixture_map


def test_round_trip_detects_a_changed_map(fixture_map, fixture_osm, tmp_path):
    back = read_lanelet2(fixture_osm, ORIGIN)
    moved = build_fixture_map()
    moved.lines[11] = type(moved.lines[11])(11, moved.lines[11].points + [0, 0.01, 0],
                                            "line_thin", "dashed")
    assert moved != back


def test_file_is_real_lanelet2(fixture_osm):
    root = ET.parse(fixture_osm).getroot()
    ways = {w.get("id"): {t.get("k"): t.get("v") for t in w.iter("tag")} for w in root.iter("way")}
    assert ways["20"] == {"type": "traffic_light", "subtype": "red_yellow_green", "height": "1.0"}
    assert ways["11"]["type"] == "line_thin" and ways["11"]["subtype"] == "dashed"
    rels = {r.get("id"): r for r in root.iter("relation")}
    assert {t.get("k"): t.get("v") for t in rels["30"].iter("tag")} == {
        "type": "regulatory_element", "subtype": "traffic_light"}
    roles = {m.get("role"): m.get("ref") for m in rels["30"].iter("member")}
    assert roles == {"refers": "20", "ref_line": "14"}
    # bounds that meet share their end points (the routing graph needs it)
    nodes = [n.get("ref") for w in root.iter("way") if w.get("id") in ("10", "11") for n in w.iter("nd")]
    assert len(nodes) == len(set(nodes))  # lines 10 and 11 are parallel: nothing shared
    stop = [n.get("ref") for w in root.iter("way") if w.get("id") == "14" for n in w.iter("nd")]
    line11 = [n.get("ref") for w in root.iter("way") if w.get("id") == "11" for n in w.iter("nd")]
    assert not set(stop) & set(line11)  # the stop line ends on the centre line at x=-1: no vertex there


def test_lane_borders_are_visible_bounds_of_road_lanelets(fixture_map):
    assert [b.id for b in fixture_map.lane_borders] == [10, 11, 12]
    assert [b.kind for b in fixture_map.lane_borders] == ["curb", "dashed", "road_border"]
    # the crosswalk's virtual bounds are not lane borders, and it is no road lanelet
    assert len(fixture_map.road_lanelets) == 2


def test_light_facing_and_box(fixture_map, fixture_osm):
    light = read_lanelet2(fixture_osm, ORIGIN).traffic_lights[20]
    np.testing.assert_allclose(light.facing, [-1, 0, 0], atol=1e-5)  # file holds ~1e-6 m
    np.testing.assert_allclose(light.center, [2.0, -4.5, 4.5], atol=1e-6)
    np.testing.assert_allclose(light.size, [0.35, 0.3, 1.0], atol=1e-6)


def test_light_facing_follows_its_lanelet_when_the_line_runs_the_other_way(tmp_path):
    hd = build_fixture_map()
    t = hd.traffic_lights[20]
    hd.traffic_lights[20] = type(t)(20, t.points[::-1], t.height)  # drawn right to left
    assert t.facing @ hd.traffic_lights[20].facing < 0
    back = read_lanelet2(write_lanelet2(hd, tmp_path / "m.osm"), ORIGIN)
    np.testing.assert_allclose(back.traffic_lights[20].facing, [-1, 0, 0], atol=1e-5)


def test_origin_from_extent_keeps_geometry(fixture_map, fixture_osm):
    auto = read_lanelet2(fixture_osm)
    assert abs(auto.origin.lat - ORIGIN.lat) < 1e-3 and abs(auto.origin.lon - ORIGIN.lon) < 1e-3
    a = fixture_map.lines[10].points
    b = auto.lines[10].points
    # same shape up to a translation (metres over 150 m: curvature of the earth is negligible)
    np.testing.assert_allclose(np.diff(a, axis=0), np.diff(b, axis=0), atol=1e-3)


def test_summary_numbers(fixture_map):
    s = map_summary(fixture_map)
    straight = 60.0
    def arc(r):
        # the test map samples the arc with 20 points: chord length, not the ideal arc
        return 2 * r * np.sin(np.pi / 4 / 19) * 19
    def curve_len(r):
        xy = arc(r)
        z = 0.02 * r * np.pi / 2
        return np.hypot(xy, z)
    assert s["lanelets"] == 3 and s["road_lanelets"] == 2 and s["traffic_lights"] == 1
    assert s["lane_border_km"]["curb"] == pytest.approx((straight + curve_len(43.5)) / 1000, abs=1e-4)
    assert s["lane_border_km"]["dashed"] == pytest.approx((straight + curve_len(40.0)) / 1000, abs=1e-4)
    assert s["lane_border_km"]["road_border"] == pytest.approx((straight + curve_len(36.5)) / 1000, abs=1e-4)
    assert s["lane_border_km_total"] == pytest.approx(sum(s["lane_border_km"].values()), abs=1e-3)
    assert s["extent_m"]["size"][0] == pytest.approx(60 + 43.5, abs=1e-3)


def test_map_info_cli_json(fixture_osm):
    r = CliRunner().invoke(main, ["map-info", str(fixture_osm), "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert "centre of its extent" in r.stderr   # the frame it fell back to is said
    for key in ("lanelets", "road_lanelets", "lane_border_km", "traffic_lights", "extent_m"):
        assert key in s
    assert s["road_lanelets"] == 2 and s["traffic_lights"] == 1


def test_map_info_cli_text(fixture_osm):
    r = CliRunner().invoke(main, ["map-info", str(fixture_osm)])
    assert r.exit_code == 0
    assert "road: 2" in r.output and "traffic lights 1" in r.output and "curb" in r.output


def test_help_explains_itself():
    r = CliRunner().invoke(main, ["--help"])
    assert r.exit_code == 0 and "map-info" in r.output and "sparse HD map" in r.output
    r = CliRunner().invoke(main, ["map-info", "--help"])
    assert r.exit_code == 0 and "--json" in r.output and "lane_border_km" in r.output


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("case, expected", [
    ("missing", "file not found"),
    ("empty", "file is empty"),
    ("truncated", "malformed or truncated XML"),
    ("garbage", "malformed or truncated XML"),
    ("not_osm", "not an OSM file"),
    ("no_nodes", "no nodes"),
    ("no_road", "no road lanelets"),
    ("directory", "is a directory"),
])
def test_bad_maps_give_one_line_and_status_2(tmp_path, fixture_osm, case, expected):
    text = fixture_osm.read_text()
    if case == "missing":
        path = tmp_path / "nope.osm"
    elif case == "empty":
        path = _write(tmp_path, "e.osm", "")
    elif case == "truncated":
        path = _write(tmp_path, "t.osm", text[: len(text) // 2])
    elif case == "garbage":
        path = _write(tmp_path, "g.osm", "\x00\x01 this is not xml")
    elif case == "not_osm":
        path = _write(tmp_path, "h.osm", "<html><body/></html>")
    elif case == "no_nodes":
        path = _write(tmp_path, "n.osm", "<osm version='0.6'></osm>")
    elif case == "no_road":
        root = ET.fromstring(text)
        for rel in root.iter("relation"):
            for tag in rel.iter("tag"):
                if tag.get("k") == "subtype" and tag.get("v") == "road":
                    tag.set("v", "sidewalk")
        path = tmp_path / "s.osm"
        ET.ElementTree(root).write(path)
    else:
        path = tmp_path / "dir.osm"
        path.mkdir()
    with pytest.raises(MapError, match=expected) as exc:
        read_lanelet2(path)
    assert str(path) in str(exc.value)
    r = CliRunner().invoke(main, ["map-info", str(path)])
    assert r.exit_code == 2
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0]
    assert "Traceback" not in r.output


def test_real_map_quirks_lanelet_with_one_bound_and_partial_ele(tmp_path, fixture_osm):
    root = ET.parse(fixture_osm).getroot()
    # drop the right bound of lanelet 101 (real maps have such lanelets)
    for rel in root.iter("relation"):
        if rel.get("id") == "101":
            for m in list(rel.iter("member")):
                if m.get("role") == "right":
                    rel.remove(m)
    # half of the nodes lose their elevation: Lanelet2 reads them at 0
    for i, node in enumerate(root.iter("node")):
        if i % 2:
            for tag in list(node.iter("tag")):
                if tag.get("k") == "ele":
                    node.remove(tag)
    path = tmp_path / "quirks.osm"
    ET.ElementTree(root).write(path)
    hd = read_lanelet2(path)
    assert hd.lanelets_missing_bounds == [101]
    assert hd.origin.alt == 0.0
    s = map_summary(hd)
    assert s["road_lanelets"] == 2 and s["lanelets_missing_bounds"] == 1
    r = CliRunner().invoke(main, ["map-info", str(path)])
    assert r.exit_code == 0 and "1 lanelets have a missing bound" in r.output
