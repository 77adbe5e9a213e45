"""The drivable area's edges the city writes as road_border lines (sparseloc.sim.edges)."""

import cv2
import numpy as np
import pytest

from sparseloc.maps import GeoOrigin, HdMap, Lanelet, LineString, MapIndex
from sparseloc.sim.city import CityConfig, generate_city
from sparseloc.sim.edges import drivable_edges
from sparseloc.sim.shapes import lanelet_polygon

SMALL = CityConfig(blocks_x=3, blocks_y=3)


def _line(i, xy, typ):
    xy = np.asarray(xy, float)
    return LineString(i, np.c_[xy, np.zeros(len(xy))], typ)


def _inside_any(polys, p) -> bool:
    return any(cv2.pointPolygonTest(P.astype(np.float32).reshape(-1, 1, 2), (float(p[0]), float(p[1])), False) > 0
               for P in polys)


def test_one_lanelet_edges_where_no_visible_border_runs():
    # a 20 m x 3.5 m lanelet: painted left bound, virtual right bound; the label ends on all four
    # sides, the map shows only the left one
    left = _line(1, [[0, 3.5], [20, 3.5]], "line_thin")
    right = _line(2, [[0, 0], [20, 0]], "virtual")
    hd = HdMap(GeoOrigin(0, 0, 0), {1: left, 2: right}, {3: Lanelet(3, 1, 2, "road")})
    edges = drivable_edges(hd, clearance=0.4)
    assert edges
    P = np.concatenate(edges)
    # on the rectangle's outline (a tenth of a metre raster), never near the painted bound
    to_outline = np.minimum.reduce([P[:, 0], 20 - P[:, 0], P[:, 1], 3.5 - P[:, 1]])
    assert np.all(np.abs(to_outline) < 0.12)
    assert np.all(3.5 - P[:, 1] > 0.4 - 0.12)
    # the virtual side and both ends, less the clearance at the painted corners
    total = sum(np.linalg.norm(np.diff(E, axis=0), axis=1).sum() for E in edges)
    assert total == pytest.approx(20 + 2 * (3.5 - 0.4), abs=0.5)
    # a map whose every side is visible (curbs along, road borders across) has no such edge
    boxed = {i: _line(i, xy, typ) for i, xy, typ in
             ((1, [[0, 3.5], [20, 3.5]], "curbstone"), (2, [[0, 0], [20, 0]], "curbstone"),
              (4, [[0, 0], [0, 3.5]], "road_border"), (5, [[20, 0], [20, 3.5]], "road_border"))}
    hd2 = HdMap(GeoOrigin(0, 0, 0), boxed, {3: Lanelet(3, 1, 2, "road")})
    assert drivable_edges(hd2) == []


@pytest.fixture(scope="module")
def cities():
    return generate_city(5, SMALL), generate_city(5, CityConfig(blocks_x=3, blocks_y=3, road_edges=False))


def test_city_edges_are_added_after_everything_else(cities):
    with_edges, without = cities
    new = sorted(set(with_edges.map.lines) - set(without.map.lines))
    assert new and min(new) > max(without.map.lines)
    assert {with_edges.map.lines[i].type for i in new} == {"road_border"}
    for i, ls in without.map.lines.items():
        np.testing.assert_array_equal(with_edges.map.lines[i].points, ls.points)
    assert with_edges.map.lanelets == without.map.lanelets
    assert len(with_edges.markings) == len(without.markings) and len(with_edges.curbs) == len(without.curbs)
    assert len(with_edges.boxes) == len(without.boxes) and len(with_edges.ground) == len(without.ground)


def test_city_edges_bound_the_drivable_label(cities):
    hd = cities[0].map
    polys = [lanelet_polygon(hd, ll)[:, :2] for ll in hd.road_lanelets]
    edges = [ls for ls in hd.lines.values() if ls.type == "road_border"]
    checked = 0
    for ls in edges[::3]:
        P = ls.points[:, :2]
        for a, b in zip(P[:-1], P[1:]):
            if np.linalg.norm(b - a) < 0.6:
                continue
            m, d = (a + b) / 2, (b - a) / np.linalg.norm(b - a)
            n = np.array([-d[1], d[0]])
            # road on exactly one side of the edge: the label ends there
            assert _inside_any(polys, m + 0.3 * n) != _inside_any(polys, m - 0.3 * n)
            checked += 1
    assert checked > 20


def test_road_borders_are_lane_borders_even_without_a_lanelet(cities):
    hd = cities[0].map
    standalone = {i for i, ls in hd.lines.items() if ls.type == "road_border"}
    ids = {b.id for b in hd.lane_borders}
    assert standalone <= ids
    bounds = {b for ll in hd.road_lanelets for b in (ll.left, ll.right)}
    # other lines that bound no lanelet (the parking lanes' outer curbs) stay out
    assert ids - standalone <= bounds
    index = MapIndex(hd)
    assert set(np.unique(index.point_border)) == set(range(len(hd.lane_borders)))
