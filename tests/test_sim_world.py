import numpy as np
import pytest

from sparseloc.maps import read_lanelet2, write_lanelet2
from sparseloc.sim.city import CityConfig, generate_city
from sparseloc.sim.lanegraph import LaneGraph
from sparseloc.sim.signals import GREEN, SignalPlan

SMALL = CityConfig(blocks_x=4, blocks_y=3)


@pytest.fixture(scope="module")
def city():
    return generate_city(11, SMALL)


def test_deterministic_for_a_seed(city):
    again = generate_city(11, SMALL)
    assert again.map == city.map
    assert len(again.boxes) == len(city.boxes) and len(again.trees) == len(city.trees)
    assert generate_city(12, SMALL).map != city.map


def test_line_types_match_the_paint(city):
    hd = city.map
    painted = {m.line_id: m for m in city.markings}
    curbs = {c.line_id for c in city.curbs}
    for ls in hd.lines.values():
        if ls.type in ("line_thin", "line_thick"):
            m = painted[ls.id]
            assert m.pattern == (ls.subtype or "solid")
            assert m.width == pytest.approx(0.12 if ls.type == "line_thin" else 0.25)
            np.testing.assert_allclose(m.points, ls.points[:, :2])
        elif ls.type == "curbstone":
            assert ls.id in curbs
        elif ls.type == "stop_line":
            assert painted[ls.id].pattern == "stop"
        else:   # virtual bounds, and the drivable area's unpainted edges in intersections
            assert ls.type in ("virtual", "road_border") and ls.id not in painted and ls.id not in curbs
    # every visible lane border is painted, a curb, or the edge of the drivable label
    for b in hd.lane_borders:
        assert b.id in painted or b.id in curbs or b.type == "road_border"


def test_points_lie_on_the_terrain(city):
    for ls in list(city.map.lines.values())[:200]:
        z = city.terrain.height(ls.points[:, 0], ls.points[:, 1])
        np.testing.assert_allclose(ls.points[:, 2], z, atol=1e-9)
    z = city.map.extent()
    assert z[1][2] - z[0][2] > 0.5  # hills


def test_city_has_the_variety_the_issue_asks_for():
    kinds, lanes, ground, degrees = set(), set(), set(), set()
    for seed in range(4):
        w = generate_city(seed, SMALL)
        kinds |= {b.kind for b in w.map.lane_borders}
        ground |= {g.kind for g in w.ground}
        lanes |= _lanes_per_direction(w)
        degrees |= _intersection_degrees(w)
    assert {"solid", "dashed", "double", "curb"} <= kinds
    assert {"road", "sidewalk", "parking", "parking_bay", "crosswalk", "grass"} <= ground
    assert {3, 4} <= degrees  # T- and X-intersections
    assert lanes == {1, 2, 3}


def _lanes_per_direction(w):
    g = LaneGraph(w.map)
    out = set()
    for i in g.lanelet_ids:
        n, j = 1, i
        while (j := g.neighbour(j, "left")) is not None:
            n += 1
        j = i
        while (j := g.neighbour(j, "right")) is not None:
            n += 1
        out.add(n)
    return out


def _intersection_degrees(w):
    """Number of streets meeting at each lit intersection, from the rules' light facings."""
    plan = SignalPlan(w.map)
    groups = {}
    for rid, c in plan.cycles.items():
        groups.setdefault((round(c.period, 6), round(c.offset % (c.period / 2), 6)), []).append(rid)
    return {len(v) for v in groups.values()}


def test_lane_graph_has_no_dead_ends_and_lane_changes(city):
    g = LaneGraph(city.map)
    assert all(g.successors(i) for i in g.lanelet_ids)
    assert any(g.neighbour(i, "left") or g.neighbour(i, "right") for i in g.lanelet_ids)


def test_lights_face_their_approach_and_hang_at_plausible_heights(city):
    hd = city.map
    assert hd.traffic_lights
    for rule in hd.rules.values():
        lanes = [ll for ll in hd.lanelets.values() if rule.id in ll.regulatory]
        assert lanes and rule.stop_line is not None
        for lid in rule.lights:
            t = hd.traffic_lights[lid]
            ground = city.terrain.height(t.center[0], t.center[1])
            assert 2.5 <= t.center[2] - ground <= 6.0
            for ll in lanes:
                R = hd.lines[ll.right].points
                R = R[::-1] if ll.right_inverted else R
                d = R[-1, :2] - R[-2, :2]
                assert float(np.dot(d, t.facing[:2])) < 0   # lamps shine against the traffic
                assert np.linalg.norm(t.center[:2] - R[-1, :2]) < 25.0


def test_map_round_trips_through_lanelet2(city, tmp_path):
    path = write_lanelet2(city.map, tmp_path / "city.osm")
    assert read_lanelet2(path, city.map.origin) == city.map


def test_signals_alternate_between_crossing_approaches(city):
    plan = SignalPlan(city.map, seed=3)
    assert set(plan.light_states(0.0).values()) <= {"R", "Y", "G"}
    for rid, c in plan.cycles.items():
        states = [c.state(t) for t in np.arange(0, c.period, 0.5)]
        assert {"R", "Y", "G"} == set(states)
        # crossing approaches of the same intersection are never green together
        for rid2, c2 in plan.cycles.items():
            if c2.period == c.period and abs((c2.offset - c.offset) % c.period - c.period / 2) < 1e-6:
                both = [c.state(t) == GREEN and c2.state(t) == GREEN for t in np.arange(0, c.period, 0.5)]
                assert not any(both)
