"""Camera renderer: label edges on the map's lane borders, paint, lights, depth order, near-plane
clipping, determinism, bad input. Small seeded worlds built from the fixture map."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import build_fixture_map

from sparseloc.geometry import PinholeCamera, forward_camera_extrinsic, pose
from sparseloc.maps import HdMap, LineString, TrafficLight, resample_polyline
from sparseloc.sim.render import (KIND_BOX, KIND_LIGHT, KIND_MOVER, Appearance, Renderer,
                                  decode_instance, encode_jpeg, instance_code, paint_order)
from sparseloc.sim.world import Box3d, Curb, GroundPolygon, Marking, Terrain, Tree, World

LIGHT_ID = 20
TERRAIN = Terrain(0.0, np.array([[0.8, 2 * np.pi / 220, 2 * np.pi / 700, 0.4],
                                 [0.4, -2 * np.pi / 400, 2 * np.pi / 300, 1.3]]))
PLAIN = Appearance(noise_sigma=0.0, haze=0.0, motion_blur_px=0.0)
COARSE = 0.25          # m/px of the ground rasters where paint does not matter (faster)


def band(offset: float) -> np.ndarray:
    """(M,2) xy of the fixture street's line at lateral ``offset`` (m, left positive)."""
    x = np.linspace(-60, 0, 13)
    a = np.linspace(0, np.pi / 2, 20)[1:]
    r = 40.0 - offset
    return np.concatenate([np.stack([x, np.full_like(x, offset)], axis=1),
                           np.stack([r * np.sin(a), 40.0 - r * np.cos(a)], axis=1)])


def lifted_map(terrain: Terrain, light_facing=(-1.0, 0.0)) -> HdMap:
    """The fixture map with every point on the terrain; the light 4.5 m above it."""
    hd = build_fixture_map()
    lines = {}
    for i, ls in hd.lines.items():
        P = ls.points.copy()
        P[:, 2] = terrain.height(P[:, 0], P[:, 1])
        lines[i] = LineString(i, P, ls.type, ls.subtype, dict(ls.attributes))
    z = float(terrain.height(2.0, -4.5))
    light = TrafficLight.from_box(LIGHT_ID, [2.0, -4.5, z + 4.5], 0.35, 1.0, light_facing)
    return HdMap(hd.origin, lines, hd.lanelets, {LIGHT_ID: light}, hd.rules)


def street_world(extra_boxes=(), terrain: Terrain = TERRAIN, light_facing=(-1.0, 0.0),
                 trees=True) -> World:
    """The fixture street: asphalt, sidewalks, crosswalk, dashed centre line, stop line, curb,
    a building, a parked car, a tree and the light on its pole."""
    hd = lifted_map(terrain, light_facing)
    strip = lambda a, b: np.concatenate([band(a), band(b)[::-1]])  # noqa: E731
    ground = [GroundPolygon("grass", np.array([[-90, -40], [70, -40], [70, 70], [-90, 70]], float)),
              GroundPolygon("sidewalk", strip(-3.5, -6.5)), GroundPolygon("sidewalk", strip(6.5, 3.5)),
              GroundPolygon("road", strip(3.5, -3.5)),
              GroundPolygon("crosswalk", np.array([[-30, -3.5], [-27, -3.5], [-27, 3.5], [-30, 3.5]], float))]
    markings = [Marking(hd.lines[11].points[:, :2], 0.12, "dashed", "white", 0.0, (3.0, 6.0), 11),
                Marking(hd.lines[14].points[:, :2], 0.3, "stop", "white", 0.0, (3.0, 6.0), 14)]
    curbs = [Curb(hd.lines[10].points[:, :2], 0.12, 10)]

    def on_ground(x, y, size, yaw=0.0, color=(150, 140, 130), kind="building"):
        z = float(terrain.height(x, y))
        return Box3d(np.array([x, y, z + size[2] / 2]), np.array(size, float), yaw, color, kind)

    zl = float(terrain.height(2.45, -4.5))
    boxes = [on_ground(-15.0, -15.0, (20.0, 10.0, 12.0)),
             on_ground(-12.0, 1.8, (4.4, 1.8, 1.5), 0.0, (160, 20, 25), "car"),
             Box3d(np.array([2.45, -4.5, zl + 2.5]), np.array([0.18, 0.18, 5.0]), 0.0, (70, 72, 75), "pole"),
             *extra_boxes]
    tree_list = ([Tree(np.array([-20.0, -5.5, float(terrain.height(-20.0, -5.5))]), 2.5, 0.2, 2.0)]
                 if trees else [])
    return World(map=hd, terrain=terrain, ground=ground, markings=markings, curbs=curbs,
                 boxes=boxes, trees=tree_list, bounds=(-90.0, -40.0, 70.0, 70.0), seed=0, name="street")


CAMERA = PinholeCamera.from_fov(480, 270, 70.0, forward_camera_extrinsic(1.5, 0.0, 1.5, np.radians(2.0)))


def vehicle_pose(x: float, y: float, yaw: float = 0.0, terrain: Terrain = TERRAIN):
    return pose(x, y, float(terrain.height(x, y)), yaw=yaw)


@pytest.fixture(scope="module")
def renderer() -> Renderer:
    return Renderer(street_world(), CAMERA, seed=3)


def edge_distance(label: np.ndarray, u: float, v: float, r: int = 3) -> float:
    """Distance (px) from (u, v) to the nearest label edge: the midpoint of two 4-neighbour
    pixels with different labels (inf when there is none within ``r`` px)."""
    c, q = int(round(u)), int(round(v))
    w = label[q - r:q + r + 1, c - r:c + r + 1].astype(int)
    yy, xx = np.mgrid[q - r:q + r + 1, c - r:c + r + 1].astype(float)
    mids = [np.stack([(xx[:, 1:] + xx[:, :-1]) / 2, yy[:, 1:]], -1)[w[:, 1:] != w[:, :-1]],
            np.stack([xx[1:], (yy[1:] + yy[:-1]) / 2], -1)[w[1:] != w[:-1]]]
    m = np.concatenate(mids)
    return float(np.hypot(m[:, 0] - u, m[:, 1] - v).min()) if len(m) else np.inf


def border_hits(frame, T, hd: HdMap, max_depth: float = 30.0) -> np.ndarray:
    """Distance (px) from every unoccluded lane-border point closer than ``max_depth`` to the
    nearest edge of the drivable label."""
    out = []
    for ls in hd.lane_borders:
        P = resample_polyline(ls.points, 0.25)
        p = CAMERA.project(P, T, margin=4.0)
        keep = p.valid & (p.depth < max_depth)
        for u, v in p.uv[keep]:
            c, q = int(round(u)), int(round(v))
            if (frame.instance[q - 3:q + 4, c - 3:c + 4] != -1).any():
                continue            # a box, tree or pole hides the border here
            out.append(edge_distance(frame.drivable, u, v))
    return np.array(out)


@pytest.mark.parametrize("xy_yaw", [(-40.0, -1.75, 0.0), (-15.0, -1.75, 0.15), (8.0, 2.0, 0.45)])
def test_lane_borders_lie_on_label_edges(renderer, xy_yaw):
    x, y, yaw = xy_yaw
    T = vehicle_pose(x, y, yaw)
    frame = renderer.render(T, direct_lanelets=[100], appearance=PLAIN)
    assert frame.image.shape == (270, 480, 3) and frame.image.dtype == np.uint8
    assert frame.drivable.shape == (270, 480) and set(np.unique(frame.drivable)) <= {0, 1, 2}
    dist = border_hits(frame, T, renderer.world.map)
    assert len(dist) > 100
    assert np.all(dist <= 1.5), f"{np.sum(dist > 1.5)} of {len(dist)} border points are off a label edge"
    assert np.median(dist) < 0.75
    # the direct lane is on the right of the centre line, the alternative on its left
    p = CAMERA.project(np.array([[x + 12.0, y, float(TERRAIN.height(x + 12, y))]]), T).uv[0]
    assert frame.drivable[int(round(p[1])), int(round(p[0]))] == 0


def test_label_classes_and_objects(renderer):
    T = vehicle_pose(-40.0, -1.75)
    frame = renderer.render(T, direct_lanelets=[101], appearance=PLAIN)
    def label_at(x, y):
        u, v = np.round(CAMERA.project(np.array([[x, y, float(TERRAIN.height(x, y))]]), T).uv[0]).astype(int)
        return frame.drivable[v, u]
    assert label_at(-28.0, -1.75) == 1          # own lane, now alternative
    assert label_at(-28.0, 1.75) == 0           # the other lane is the direct one
    assert label_at(-28.0, -5.0) == 2           # sidewalk
    # the parked car hides the road: background
    car = np.array([[-12.0, 1.8, float(TERRAIN.height(-12, 1.8)) + 0.75]])
    u, v = np.round(CAMERA.project(car, T).uv[0]).astype(int)
    assert frame.instance[v, u] == instance_code(KIND_BOX, 1)
    assert frame.drivable[v, u] == 2
    assert (frame.drivable[:20] == 2).all()     # sky


def test_markings_brighter_than_asphalt(renderer):
    T = vehicle_pose(-40.0, -1.75)
    frame = renderer.render(T, direct_lanelets=[100], appearance=PLAIN)
    gray = frame.image.astype(float).mean(axis=2)
    diffs = []
    for k in range(8):                          # middles of the dashes of line 11 (3 m paint, 6 m gap)
        x = -58.5 + 9.0 * k
        if not -36.0 < x < -12.0:
            continue
        pts = np.array([[x, yy, float(TERRAIN.height(x, yy))] for yy in (0.0, -0.6, 0.6)])
        (u0, v0), (u1, v1), (u2, v2) = np.round(CAMERA.project(pts, T).uv).astype(int)
        diffs.append(gray[v0, u0] - max(gray[v1, u1], gray[v2, u2]))
    assert len(diffs) >= 2
    assert min(diffs) > 25.0, diffs


def test_light_label_box_occlusion_and_facing():
    T = vehicle_pose(-40.0, -1.75)
    states = {LIGHT_ID: "G"}
    world = street_world()
    r = Renderer(world, CAMERA, seed=1, ground_resolution=COARSE)
    frame = r.render(T, direct_lanelets=[100], appearance=PLAIN, light_states=states)
    assert [lab.light_id for lab in frame.lights] == [LIGHT_ID]
    lab = frame.lights[0]
    c = CAMERA.project(world.map.traffic_lights[LIGHT_ID].center[None], T).uv[0]
    x1, y1, x2, y2 = lab.box
    assert x1 <= c[0] <= x2 and y1 <= c[1] <= y2
    assert y2 - y1 >= 3.0 and lab.color == "G" and not lab.truncated
    assert lab.occluded < 0.05
    # the lit lamp is bright green in the image, at the lower third of the face
    u, v = int(round(c[0])), int(round(y1 + (y2 - y1) * 5 / 6))
    g = frame.image[v - 1:v + 2, u - 1:u + 2].reshape(-1, 3).max(axis=0)
    assert g[1] > 200 and g[1] > g[0] + 60

    # a sign between the camera and the light hides part of it
    cam = CAMERA.T_world_camera(T)[:3, 3]
    light_c = world.map.traffic_lights[LIGHT_ID].center
    s = 0.7
    mid = cam + s * (light_c - cam)
    sign = Box3d(mid, np.array([0.1, 0.35 * s * 0.6, 1.0 * s * 0.5]), 0.0, (30, 90, 160), "sign")
    r2 = Renderer(street_world([sign]), CAMERA, seed=1, ground_resolution=COARSE)
    lab2 = r2.render(T, direct_lanelets=[100], appearance=PLAIN, light_states=states).lights
    assert len(lab2) == 1 and lab2[0].occluded > 0.15 and lab2[0].occluded > lab.occluded + 0.1

    # without light_states the lamp comes from the seeded signal plan
    default = r.render(T, direct_lanelets=[100], appearance=PLAIN).lights
    assert default[0].color == r.default_light_states()[LIGHT_ID] in ("R", "Y", "G")

    # a light facing away gets no label, nor does a light beyond 80 m
    r3 = Renderer(street_world(light_facing=(1.0, 0.0)), CAMERA, seed=1, ground_resolution=COARSE)
    assert r3.render(T, direct_lanelets=[100], appearance=PLAIN).lights == []
    assert r.render(vehicle_pose(-80.0, -1.75), direct_lanelets=[100], appearance=PLAIN).lights == []


def test_near_box_occludes_far_box():
    T = vehicle_pose(-40.0, -1.75)
    # a long wall whose near end is closer to the camera than the car in front of it
    # (a sort by centre or by nearest point gets this wrong), and a near box before a far one
    wall = Box3d(np.array([-17.5, -9.0, 0.0]), np.array([35.0, 1.0, 8.0]), 0.0, (200, 200, 200), "building")
    car = Box3d(np.array([-15.0, -5.5, 0.0]), np.array([4.0, 1.8, 1.5]), 0.0, (20, 40, 160), "car")
    far = Box3d(np.array([-5.0, 1.75, 0.0]), np.array([3.0, 3.0, 3.0]), 0.0, (240, 240, 240), "building")
    near = Box3d(np.array([-25.0, 1.75, 0.0]), np.array([1.0, 1.0, 1.0]), 0.0, (10, 200, 10), "sign")
    flat = Terrain()
    lift = lambda b: Box3d(b.center + [0, 0, b.size[2] / 2], b.size, b.yaw, b.color, b.kind)  # noqa: E731
    boxes = [lift(b) for b in (wall, car, far, near)]
    world = street_world(boxes, terrain=flat, trees=False)
    r = Renderer(world, CAMERA, seed=0, ground_resolution=COARSE)
    frame = r.render(vehicle_pose(-40.0, -1.75, terrain=flat), direct_lanelets=[100], appearance=PLAIN)
    n0 = 3   # the street world has 3 boxes of its own
    def code_at(p):
        u, v = np.round(CAMERA.project(np.array([p]), T).uv[0]).astype(int)
        return frame.instance[v, u]
    assert code_at([-15.0, -5.5, 0.75]) == instance_code(KIND_BOX, n0 + 1)     # car before the wall
    assert code_at([-25.0, 1.75, 0.5]) == instance_code(KIND_BOX, n0 + 3)      # near before far
    assert (frame.instance == instance_code(KIND_BOX, n0 + 2)).sum() > 50     # far still seen around it
    assert (frame.instance == instance_code(KIND_BOX, n0 + 0)).sum() > 500    # the wall is seen
    # the colour buffer agrees: the near box is green where it covers the far one
    u, v = np.round(CAMERA.project(np.array([[-25.0, 1.75, 0.5]]), T).uv[0]).astype(int)
    px = frame.image[v, u].astype(int)
    assert px[1] > px[0] + 40 and px[1] > px[2] + 40


def test_hill_crest_hides_what_is_behind_it():
    # the camera in a valley, a 6 m ridge 35 m ahead, a box behind it
    ridge = Terrain(0.0, np.array([[3.0, 2 * np.pi / 70, 0.0, np.pi / 2 + 2 * np.pi / 70 * 10]]))
    box = Box3d(np.array([15.0, -1.75, float(ridge.height(15, -1.75)) + 1.0]), np.array([3.0, 3.0, 2.0]),
                0.0, (255, 0, 0), "sign")
    r = Renderer(street_world([box], terrain=ridge, trees=False), CAMERA, seed=0, ground_resolution=COARSE)
    T = vehicle_pose(-45.0, -1.75, terrain=ridge)
    f = r.render(T, direct_lanelets=[100], appearance=PLAIN)
    assert not (f.instance == instance_code(KIND_BOX, 3)).any()          # behind the crest
    assert (f.instance == instance_code(KIND_BOX, 1)).sum() > 50          # the car on the ridge
    for x in (-35.0, -31.0, -24.0):                                      # the road up the slope
        p = np.array([[x, -1.75, float(ridge.height(x, -1.75))]])
        u, v = np.round(CAMERA.project(p, T).uv[0]).astype(int)
        assert f.instance[v, u] == -1 and f.drivable[v, u] == 0
        assert f.image[v, u].astype(int).sum() < 3 * 150                   # asphalt, not haze
    dist = border_hits(f, T, r.world.map, max_depth=20.0)     # the slope's own horizon is ~24 m
    assert len(dist) > 50 and np.all(dist <= 1.5)


def test_paint_order_is_exact_for_separated_boxes():
    rng = np.random.default_rng(4)
    for _ in range(20):
        # two unit boxes, one behind the other along a random direction from the camera
        cam = np.array([0.0, 0.0, 1.5])
        a = rng.uniform(-np.pi, np.pi)
        d = np.array([np.cos(a), np.sin(a)])
        c1, c2 = d * rng.uniform(4, 10), d * rng.uniform(14, 30)
        boxes = [Box3d(np.array([*c, 1.0]), np.array([1.5, 1.5, 2.0]), rng.uniform(0, np.pi))
                 for c in (c2, c1)]
        corners = np.stack([b.corners() for b in boxes])
        bbox = np.array([[0.0, 0.0, 10.0, 10.0]] * 2)
        order = paint_order(corners, cam, bbox)
        assert order.tolist() == [0, 1]          # the far box first


def test_nothing_behind_the_camera_is_drawn(renderer):
    T = vehicle_pose(-40.0, -1.75)
    base = renderer.render(T, direct_lanelets=[100])
    behind = Box3d(np.array([-47.0, -1.75, float(TERRAIN.height(-47, -1.75)) + 1.0]),
                   np.array([4.5, 1.8, 2.0]), 0.0, (255, 0, 0), "car")
    with_box = renderer.render(T, direct_lanelets=[100], movers=[behind])
    assert np.array_equal(base.image, with_box.image)
    assert np.array_equal(base.drivable, with_box.drivable)
    # a long truck beside the car, reaching from behind the camera to ahead of it: only what is
    # ahead is drawn, and only on its side of the image
    truck = Box3d(np.array([-38.0, 1.75, float(TERRAIN.height(-38, 1.75)) + 1.5]),
                  np.array([14.0, 2.4, 3.0]), 0.0, (250, 250, 0), "car")
    f = renderer.render(T, direct_lanelets=[100], movers=[truck])
    mask = f.instance == instance_code(KIND_MOVER, 0)
    assert mask.sum() > 1000
    cols = np.nonzero(mask)[1]
    assert cols.max() < CAMERA.K[0, 2]           # the truck is on the left: nothing right of centre
    assert np.all(f.drivable[mask] == 2)


def test_deterministic_and_appearance_changes_brightness():
    T = vehicle_pose(-40.0, -1.75)
    world = street_world()
    a = Renderer(world, CAMERA, seed=7, ground_resolution=COARSE).render(T, direct_lanelets=[100])
    r = Renderer(world, CAMERA, seed=7, ground_resolution=COARSE)
    b = r.render(T, direct_lanelets=[100])
    assert np.array_equal(a.image, b.image) and np.array_equal(a.drivable, b.drivable)
    assert encode_jpeg(a.image, 85) == encode_jpeg(b.image, 85)
    rng1, rng2 = np.random.default_rng(5), np.random.default_rng(5)
    app = Appearance.random(np.random.default_rng(11))
    f1 = r.render(T, direct_lanelets=[100], appearance=app, rng=rng1)
    f2 = r.render(T, direct_lanelets=[100], appearance=app, rng=rng2)
    assert np.array_equal(f1.image, f2.image)
    dark = r.render(T, direct_lanelets=[100], appearance=Appearance(exposure=0.6))
    bright = r.render(T, direct_lanelets=[100], appearance=Appearance(exposure=1.3))
    assert bright.image.mean() > dark.image.mean() + 20
    dusk = r.render(T, direct_lanelets=[100], appearance=Appearance(
        sun_elevation=np.radians(5), color_temperature=3200, exposure=0.7))
    assert abs(dusk.image.mean() - a.image.mean()) > 5
    assert np.array_equal(dusk.drivable, a.drivable)   # labels do not depend on the look
    # the random looks vary
    means = [r.render(T, direct_lanelets=[100], appearance=Appearance.random(np.random.default_rng(s)))
             .image.mean() for s in range(4)]
    assert np.ptp(means) > 10


def test_jpeg_round_trip(renderer):
    img = renderer.render(vehicle_pose(-40.0, -1.75), direct_lanelets=[100]).image
    data = encode_jpeg(img, 90)
    assert data[:2] == b"\xff\xd8"
    back = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert back.shape == img.shape and np.abs(back.astype(int) - img).mean() < 6
    with pytest.raises(ValueError, match="uint8"):
        encode_jpeg(img.astype(np.float32), 90)


def test_bad_input(renderer):
    T = vehicle_pose(-40.0, -1.75).matrix()
    bad = T.copy()
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        renderer.render(bad, direct_lanelets=[100])
    with pytest.raises(ValueError, match="4x4"):
        renderer.render(np.eye(3), direct_lanelets=[100])
    with pytest.raises(ValueError, match="direct_lanelets"):
        renderer.render(T, direct_lanelets=[999])
    with pytest.raises(ValueError, match="light_states"):
        renderer.render(T, direct_lanelets=[100], light_states={LIGHT_ID: "blue"})
    K = CAMERA.K.copy()
    K[0, 2] = 1000.0                       # intrinsics of a bigger image
    with pytest.raises(ValueError, match="principal point"):
        Renderer(street_world(), PinholeCamera(K, 480, 270), seed=0)
    with pytest.raises(ValueError, match="shadow_strength"):
        Appearance(shadow_strength=2.0)


def test_instance_codes_round_trip():
    for kind in (KIND_BOX, KIND_LIGHT, KIND_MOVER):
        assert decode_instance(instance_code(kind, 1234)) == (kind, 1234)
