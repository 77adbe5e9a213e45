"""Shared fixtures: a small Lanelet2 map the tests build themselves, and a short simulated drive."""

from __future__ import annotations

import numpy as np
import pytest

from sparseloc.maps import GeoOrigin, HdMap, Lanelet, LineString, TrafficLight, TrafficLightRule

ORIGIN = GeoOrigin(lat=48.9931, lon=8.4029, alt=112.0)


def _arc(radius: float, start: float, stop: float, n: int, z0: float, slope: float) -> np.ndarray:
    """Points on a left-turning arc around (0, radius), rising with ``slope`` along the arc."""
    a = np.linspace(start, stop, n)
    x = radius * np.sin(a)
    y = radius * (1.0 - np.cos(a))
    s = radius * (a - start)
    return np.stack([x, y, z0 + slope * s], axis=1)


def build_fixture_map() -> HdMap:
    """Two-way street: 60 m straight then a 90° left curve (r = 40 m), one lane each way.

    Bounds: right curb (curbstone, ids 10), dashed centre line (line_thin dashed, 11), left road
    border (road_border, 12); a virtual line (13) closes a crosswalk lanelet. One traffic light
    (20) at the end of the straight, 4 m high, regulates the eastbound lanelet (100) with stop
    line 14.
    """
    w = 3.5
    straight = np.linspace(-60, 0, 13)
    def lane_line(offset: float) -> np.ndarray:
        s = np.stack([straight, np.full_like(straight, offset), np.zeros_like(straight)], axis=1)
        curve = _arc(40.0 - offset, 0.0, np.pi / 2, 20, 0.0, 0.02)
        curve[:, 1] += offset
        return np.concatenate([s, curve[1:]])

    lines = {
        10: LineString(10, lane_line(-w), "curbstone", "high"),
        11: LineString(11, lane_line(0.0), "line_thin", "dashed"),
        12: LineString(12, lane_line(w), "road_border", "", {"note": "left edge"}),
        13: LineString(13, [[-30, -w, 0], [-30, w, 0]], "virtual"),
        15: LineString(15, [[-27, -w, 0], [-27, w, 0]], "virtual"),
        14: LineString(14, [[-1.0, -w, 0], [-1.0, 0.0, 0]], "stop_line"),
    }
    light = TrafficLight.from_box(20, center=[2.0, -w - 1.0, 4.5], width=0.35, height=1.0,
                                  facing=[-1.0, 0.0])
    rule = TrafficLightRule(30, lights=(20,), stop_line=14)
    lanelets = {
        100: Lanelet(100, left=11, right=10, subtype="road", regulatory=(30,),
                     attributes={"one_way": "yes", "speed_limit": "50"}),
        101: Lanelet(101, left=11, right=12, subtype="road", left_inverted=True,
                     right_inverted=True, attributes={"one_way": "yes"}),
        102: Lanelet(102, left=13, right=15, subtype="crosswalk"),
    }
    return HdMap(origin=ORIGIN, lines=lines, lanelets=lanelets, traffic_lights={20: light},
                 rules={30: rule})


def tiny_network(height: int, width: int, **extra) -> dict:
    """Preset overrides that make the cpu network small enough for tests."""
    return {"input.height": height, "input.width": width, "fpn.channels": 16, "semantic.channels": 8,
            "roi.representation_size": 32, "rpn.batch_size_per_image": 32,
            "roi.batch_size_per_image": 32, "rpn.post_nms_top_n_test": 50, **extra}


@pytest.fixture
def fixture_map() -> HdMap:
    return build_fixture_map()


@pytest.fixture
def fixture_osm(tmp_path, fixture_map):
    from sparseloc.maps import write_lanelet2

    return write_lanelet2(fixture_map, tmp_path / "fixture.osm")


@pytest.fixture(scope="session")
def drive(tmp_path_factory):
    """A 0.3 km simulated drive in a 3×3-block city (seed 1): (Sequence, HdMap, MapIndex)."""
    from sparseloc.datasets import read_lyft_sequence
    from sparseloc.maps import MapIndex
    from sparseloc.maps.lanelet2_io import read_lanelet2
    from sparseloc.sim.city import CityConfig
    from sparseloc.sim.pipeline import simulate_drive_dataset

    out = tmp_path_factory.mktemp("sim") / "drive"
    simulate_drive_dataset(out, seed=1, length_km=0.3, city=CityConfig(blocks_x=3, blocks_y=3), progress=False)
    seq = read_lyft_sequence(out)
    hd = read_lanelet2(seq.map_path, seq.map_origin)
    return seq, hd, MapIndex(hd)
