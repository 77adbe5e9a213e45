import numpy as np
import pytest

from sparseloc.geometry import PinholeCamera, pose
from sparseloc.maps import MapIndex, resample_polyline


def test_resample_spacing_and_ends():
    P = np.array([[0, 0, 0], [3.0, 0, 0], [3.0, 4.0, 0]])
    r = resample_polyline(P, 0.5)
    assert len(r) == 15
    np.testing.assert_allclose(r[0], P[0])
    np.testing.assert_allclose(r[-1], P[-1])
    steps = np.linalg.norm(np.diff(r, axis=0), axis=1)
    np.testing.assert_allclose(steps, 0.5, atol=1e-12)
    r = resample_polyline(P, 0.4)  # 7 m / 0.4: last step shorter
    assert np.all(np.linalg.norm(np.diff(r, axis=0), axis=1) <= 0.4 + 1e-12)
    np.testing.assert_allclose(r[-1], P[-1])
    with pytest.raises(ValueError):
        MapIndex.__init__(object.__new__(MapIndex), None, spacing=0)


def test_visible_agrees_with_brute_force(fixture_map):
    index = MapIndex(fixture_map, spacing=0.5)
    cam = PinholeCamera.from_fov(640, 360, 70.0)
    rng = np.random.default_rng(5)
    for _ in range(30):
        T = pose(rng.uniform(-60, 20), rng.uniform(-4, 20), 0.0, yaw=rng.uniform(-np.pi, np.pi))
        vis = index.visible(T, cam, max_range=40.0)
        # independent: project every point, keep those inside the image, in front, within range
        p = cam.project(index.points, T)
        c = cam.T_world_camera(T)[:3, 3]
        near = np.linalg.norm(index.points[:, :2] - c[:2], axis=1) <= 40.0
        expected = np.flatnonzero(p.valid & near)
        np.testing.assert_array_equal(vis.points, index.points[expected])
        np.testing.assert_allclose(vis.uv, p.uv[expected])
        assert np.all(vis.depth > 0)


def test_visible_border_points_belong_to_visible_borders(fixture_map):
    index = MapIndex(fixture_map)
    assert {b.id for b in index.borders} == {10, 11, 12}  # virtual lines left out
    vis = index.visible(pose(-40, -1.75, 0), PinholeCamera.from_fov(640, 360, 90.0), 50.0)
    ids = {index.borders[i].id for i in vis.border}
    assert ids == {10, 11, 12}


def test_traffic_light_visible_only_when_facing_the_camera(fixture_map):
    index = MapIndex(fixture_map)
    cam = PinholeCamera.from_fov(640, 360, 70.0)
    approaching = index.visible(pose(-30, -1.75, 0), cam, 50.0)
    assert [t.id for t in approaching.lights] == [20]
    assert approaching.light_uv.shape == (1, 2)
    # from behind the light (driving west past it), the lamps face away
    behind = index.visible(pose(30, -4.5, 0, yaw=np.pi), cam, 50.0)
    assert behind.lights == ()
    # out of range
    assert index.visible(pose(-80, -1.75, 0), cam, 50.0).lights == ()


def test_empty_query_is_well_formed(fixture_map):
    index = MapIndex(fixture_map)
    vis = index.visible(pose(5000, 5000, 0), PinholeCamera.from_fov(640, 360, 70.0), 50.0)
    assert vis.points.shape == (0, 3) and vis.uv.shape == (0, 2) and vis.border.shape == (0,)
    assert vis.lights == () and vis.light_uv.shape == (0, 2)


def test_ground_plane_recovers_a_tilted_road_and_refuses_a_single_line():
    from sparseloc.maps.model import GeoOrigin, HdMap, Lanelet, LineString

    rng = np.random.default_rng(2)

    def border(y0):
        x = np.linspace(-30, 30, 61)
        y = y0 + 0.01 * x
        return np.column_stack([x, y, 0.05 * x - 0.02 * y + 1.0])

    def road(*offsets):
        lines = {i + 1: LineString(i + 1, border(y0), "line_thin", "solid") for i, y0 in enumerate(offsets)}
        if len(lines) == 1:
            lines[2] = LineString(2, border(3.5), "virtual")   # an invisible bound: not a border
        return MapIndex(HdMap(GeoOrigin(49.0, 8.4), lines, {10: Lanelet(10, left=2, right=1)}))

    index = road(-1.75, 1.75)
    n, d = index.ground_plane(np.array([3.0, 0.5]), radius=10.0)
    expected = np.array([-0.05, 0.02, 1.0]) / np.linalg.norm([-0.05, 0.02, 1.0])
    np.testing.assert_allclose(n, expected, atol=1e-9)
    for p in index.points[rng.choice(len(index.points), 10)]:
        assert n @ p + d == pytest.approx(0.0, abs=1e-9)
    single = road(0.0)
    assert single.ground_plane(np.array([0.0, 0.0]), radius=10.0) is None     # cross slope open
    assert index.ground_plane(np.array([500.0, 0.0]), radius=10.0) is None    # nothing near


def test_lanelets_at_agrees_with_on_road_and_a_scan_of_every_lanelet(fixture_map):
    """Random poses near the fixture map's roads: a lanelet is found exactly where on_road says the
    pose is on a road heading its way, and it is the lanelet a scan of every centre point picks."""
    index = MapIndex(fixture_map)
    points, dirs, half, _ = index.lane_centres
    rng = np.random.default_rng(0)
    base = points[rng.integers(0, len(points), 400)]
    yaw = np.arctan2(dirs[rng.integers(0, len(points), 400), 1], dirs[rng.integers(0, len(points), 400), 0])
    yaw = yaw + rng.choice([0.0, np.pi], 400) + rng.normal(0, 0.3, 400)
    xy = base + rng.normal(0, 2.0, (400, 2))
    T = np.tile(np.eye(4), (400, 1, 1))
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    T[:, :2, 3] = xy
    got = index.lanelets_at(T)
    for t, lane in zip(T, got):
        assert (lane >= 0) == index.on_road(t, max_offset=0.5)
        d = np.linalg.norm(points - t[:2, 3], axis=1)
        ok = (dirs @ t[:2, 0] >= np.cos(np.radians(30.0))) & (d <= half + 0.5)
        assert lane == (index.lane_centre_ids[np.flatnonzero(ok)[np.argmin(d[ok])]] if ok.any() else -1)
    assert 50 < (got >= 0).sum() < 350                      # both outcomes occur


def test_lane_successors_are_the_lanelets_whose_bounds_start_where_its_own_end(drive):
    """A city's lanelets: ``lane_successors`` agrees with the bounds themselves — b continues a
    exactly when b's left and right bounds start within 0.2 m of where a's end (its points in
    driving order), and every lanelet of a closed street grid has at least one."""
    _, hd, index = drive

    def ends(ll):
        left = hd.lines[ll.left].points[::-1 if ll.left_inverted else 1, :2]
        right = hd.lines[ll.right].points[::-1 if ll.right_inverted else 1, :2]
        return left[0], left[-1], right[0], right[-1]

    lls = hd.road_lanelets
    e = [ends(ll) for ll in lls]
    expected = [tuple(j for j in range(len(lls)) if j != i
                      and np.linalg.norm(e[j][0] - e[i][1]) < 0.2 and np.linalg.norm(e[j][2] - e[i][3]) < 0.2)
                for i in range(len(lls))]
    assert index.lane_successors == tuple(expected)
    assert all(len(s) >= 1 for s in index.lane_successors)


def test_ways_ahead_are_the_unpainted_bounds_of_each_branch(drive):
    """A city's junctions: ``unpainted_bounds`` holds exactly the road lanelets' bounds that are
    not visible lines (the connectors'), and ``ways_ahead`` of a lanelet has one entry per set of
    such bounds met along a way of three lanelets — computed here from the lanelets' bounds by
    walking every way (successors from the bounds' ends, as above)."""
    _, hd, index = drive
    lls = hd.road_lanelets
    unpainted = {b for ll in lls for b in (ll.left, ll.right) if not hd.lines[b].visible}
    assert set(index.unpainted_bounds) == unpainted and unpainted
    for b, P in index.unpainted_bounds.items():
        np.testing.assert_allclose(P, resample_polyline(hd.lines[b].points, index.spacing))

    def ends(ll):
        left = hd.lines[ll.left].points[::-1 if ll.left_inverted else 1, :2]
        right = hd.lines[ll.right].points[::-1 if ll.right_inverted else 1, :2]
        return left[0], left[-1], right[0], right[-1]

    e = [ends(ll) for ll in lls]
    succ = [[j for j in range(len(lls)) if j != i and np.linalg.norm(e[j][0] - e[i][1]) < 0.2
             and np.linalg.norm(e[j][2] - e[i][3]) < 0.2] for i in range(len(lls))]
    branching = 0
    for i in range(len(lls)):
        expected = set()
        for j in succ[i] or [None]:
            for k in (succ[j] or [None]) if j is not None else [None]:
                way = {b for q in (i, j, k) if q is not None for b in (lls[q].left, lls[q].right) if b in unpainted}
                if way:
                    expected.add(frozenset(way))
        got = index.ways_ahead(i)
        assert len(got) == len(expected), i
        # each way is the points of one expected set of bounds, each bound once
        want = [np.concatenate([index.unpainted_bounds[b] for b in sorted(w)]) for w in expected]
        assert all(sum(P.shape == Q.shape and np.array_equal(P, Q) for Q in want) == 1 for P in got), i
        branching += len(got) > 1
    assert branching >= 20           # lanelets before a junction see a way per branch
