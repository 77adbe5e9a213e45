"""Traffic-light map matching with scripted detections (PAPER §4).

The road runs along +x, the car drives its lane centre (y = -1.75). Lights face the approaching
car (-x): A on a pole right of the road, B over the lane to the left, both at x = 50.
Detections are the light centres projected with the *true* pose, boxes sized by the projected
housing, edges jittered with a seeded generator; the matcher only sees the pose *estimate*.
"""

from __future__ import annotations

import numpy as np
import pytest

from sparseloc.geometry import PinholeCamera, pose
from sparseloc.maps import GeoOrigin, HdMap, MapIndex, TrafficLight
from sparseloc.matching import (
    LightAssociation,
    LightMatcher,
    MatcherConfig,
    association_gates,
    box_center_variance,
    gated_assignment,
)
from sparseloc.observation import Detections

LANE_Y = -1.75
CAM = PinholeCamera.from_fov(640, 360, 70.0)
FOCAL = CAM.K[0, 0]
A, B, C = 1, 2, 3


def light(id: int, x: float, y: float, z: float) -> TrafficLight:
    return TrafficLight.from_box(id, center=[x, y, z], width=0.35, height=1.0, facing=[-1.0, 0.0])


def build_map(*lights: TrafficLight) -> HdMap:
    return HdMap(origin=GeoOrigin(48.99, 8.40), traffic_lights={t.id: t for t in lights})


@pytest.fixture
def two_lights() -> MapIndex:
    return MapIndex(build_map(light(A, 50.0, -4.5, 5.0), light(B, 50.0, 1.0, 5.5)))


def truth(x: float) -> np.ndarray:
    return pose(x, LANE_Y, 0.0).matrix()


def estimate(x: float, lateral: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    return pose(x, LANE_Y + lateral, 0.0, yaw=np.radians(yaw_deg)).matrix()


def scripted(T_true, lights, rng, *, extra=(), var=1.0, score=0.9) -> tuple[Detections, list[int]]:
    """Detections of ``lights`` seen from the true pose (+ ``extra`` false centres), shuffled.

    Returns the detections and, per detection, the id of the light it shows (-1: false).
    """
    boxes, owner = [], []
    for t in lights:
        p = CAM.project(t.center[None], T_true)
        assert p.depth[0] > 0
        half = 0.5 * FOCAL * np.array([t.width, t.height]) / p.depth[0]
        c = p.uv[0]
        boxes.append(np.concatenate([c - half, c + half]) + rng.normal(size=4) * np.sqrt(var))
        owner.append(t.id)
    for c in extra:
        boxes.append(np.concatenate([np.asarray(c) - [3, 8], np.asarray(c) + [3, 8]]))
        owner.append(-1)
    order = rng.permutation(len(boxes))
    boxes = np.array(boxes).reshape(-1, 4)[order]
    n = len(boxes)
    det = Detections(boxes, np.full((n, 4), 0.75 * var), np.full((n, 4), 0.25 * var),
                     np.full(n, score))
    return det, [owner[i] for i in order]


def pairs(assoc: list[LightAssociation], owner: list[int]) -> dict[int, int]:
    """light id -> id of the light the associated detection really shows."""
    return {a.light_id: owner[a.detection] for a in assoc}


def reproj(T, t: TrafficLight) -> np.ndarray:
    return CAM.project(t.center[None], T).uv[0]


# 1. a good pose -----------------------------------------------------------------------------

def test_good_pose_associates_rejects_false_and_skips_missed(two_lights):
    rng = np.random.default_rng(1)
    T = truth(10.0)
    vis = two_lights.visible(T, CAM, 80.0)
    assert [t.id for t in vis.lights] == [A, B]
    det, owner = scripted(T, vis.lights, rng, extra=[(120.0, 40.0)])
    assoc = LightMatcher().associate(T, CAM, vis.lights, det)
    assert pairs(assoc, owner) == {A: A, B: B}
    assert [a.light_id for a in assoc] == [A, B]           # in the order of the lights
    assert all(not a.tracked for a in assoc)
    for a in assoc:
        np.testing.assert_allclose(a.center, det.centers[a.detection])
    # B missed: B stays out, A still right, the false detection still alone
    det, owner = scripted(T, [vis.lights[0]], rng, extra=[(120.0, 40.0)])
    assoc = LightMatcher().associate(T, CAM, vis.lights, det)
    assert pairs(assoc, owner) == {A: A}


def test_low_scores_are_ignored(two_lights):
    rng = np.random.default_rng(2)
    T = truth(10.0)
    lights = two_lights.visible(T, CAM, 80.0).lights
    det, owner = scripted(T, lights, rng, score=0.3)
    assert LightMatcher().associate(T, CAM, lights, det) == []
    assert LightMatcher(MatcherConfig(min_score=0.2)).associate(T, CAM, lights, det) != []


# 2. a poor pose estimate, new associations -----------------------------------------------------

def test_new_association_survives_lateral_and_yaw_error_at_50m(two_lights):
    rng = np.random.default_rng(3)
    T, T_est = truth(0.0), estimate(0.0, lateral=1.5, yaw_deg=3.0)
    lights = two_lights.visible(T, CAM, 80.0).lights
    a, b = lights
    cfg = MatcherConfig()
    # the error is real: the reprojections move by more than the fixed part of the gate ...
    shift = np.linalg.norm(reproj(T_est, a) - reproj(T, a))
    assert 30.0 < shift < association_gates(np.array([48.5]), FOCAL, cfg)[0]
    # ... and more than half the separation of the two lights: A's detection is nearest to B's
    # reprojection, so nearest-first (greedy) would swap them; the one-to-one assignment does not
    det, owner = scripted(T, lights, rng)
    dA = det.centers[owner.index(A)]
    assert np.linalg.norm(dA - reproj(T_est, b)) < np.linalg.norm(dA - reproj(T_est, a))
    assert pairs(LightMatcher(cfg).associate(T_est, CAM, lights, det), owner) == {A: A, B: B}
    # alone, each light finds its detection when it is the nearest one
    for t in lights:
        det, owner = scripted(T, [t], rng)
        assert pairs(LightMatcher(cfg).associate(T_est, CAM, [t], det), owner) == {t.id: t.id}


def test_detection_beyond_gate_is_not_forced(two_lights):
    rng = np.random.default_rng(4)
    T, T_est = truth(0.0), estimate(0.0, lateral=1.5, yaw_deg=3.0)
    lights = two_lights.visible(T, CAM, 80.0).lights
    a, b = lights
    gate = association_gates(np.array([48.5]), FOCAL, MatcherConfig())[0]
    far = reproj(T_est, a) + [gate + 20.0, 0.0]   # A missed; something else 20 px past its gate
    det, owner = scripted(T, [b], rng, extra=[far])
    assert pairs(LightMatcher().associate(T_est, CAM, lights, det), owner) == {B: B}
    # a pose uncertainty given by the caller widens the gate: then it is taken
    wide = LightMatcher().associate(T_est, CAM, lights, det, pose_sigma_px=(gate + 30.0) / 3.0)
    assert pairs(wide, owner) == {A: -1, B: B}


# 3. tracking --------------------------------------------------------------------------------

def drive(index, matcher, xs, rng, *, estimate_of, lights_of=None):
    """Run the matcher along ``xs``; per frame: (x, associations, owner, visible light ids)."""
    out = []
    for k, x in enumerate(xs):
        T, T_est = truth(x), estimate_of(k, x)
        lights = index.visible(T_est, CAM, 80.0).lights if lights_of is None else lights_of
        det, owner = scripted(T, index.visible(T, CAM, 80.0).lights, rng)
        out.append((x, matcher.associate(T_est, CAM, lights, det), owner, [t.id for t in lights]))
    return out


def test_track_survives_a_pose_jump_and_ends_when_passed(two_lights):
    rng = np.random.default_rng(5)
    xs = np.arange(0.0, 60.0, 2.0)      # 20 m/s at 10 Hz
    jump = 8                             # x = 16: the estimate jumps 2 m left, 8° left

    def est(k, x):
        if k == jump:
            return estimate(x, lateral=2.0, yaw_deg=8.0)
        return estimate(x, lateral=float(rng.normal(0, 0.1)), yaw_deg=float(rng.normal(0, 0.3)))

    matcher = LightMatcher()
    frames = drive(two_lights, matcher, xs, rng, estimate_of=est)
    # a fresh matcher at the jumped pose does not find the right pairs: the jump is real
    x, T_est = xs[jump], est(jump, xs[jump])
    det, owner = scripted(truth(x), two_lights.visible(truth(x), CAM, 80.0).lights, rng)
    fresh = pairs(LightMatcher().associate(T_est, CAM, two_lights.visible(T_est, CAM, 80.0).lights,
                                           det), owner)
    assert fresh != {A: A, B: B}
    # the tracking matcher keeps both lights on their own detections through the jump
    for k, (x, assoc, owner, ids) in enumerate(frames):
        got = pairs(assoc, owner)
        assert all(got[i] == i for i in got), (x, got)       # never a wrong detection
        if k == 0:
            assert got == {A: A, B: B} and not any(a.tracked for a in assoc)
        elif 0 < k <= jump + 2:
            assert got == {A: A, B: B}, (x, got)
            assert all(a.tracked for a in assoc)
    # after the lights have left the view (passed), their tracks are gone
    _, _, _, last_ids = frames[-1]
    assert last_ids == [] and dict(matcher.tracks) == {}
    # and a light behind the camera ends its track even if the caller still passes it
    m = LightMatcher()
    lights = two_lights.lights
    det, owner = scripted(truth(30.0), lights, rng)
    assert len(m.associate(truth(30.0), CAM, lights, det)) == 2
    assert m.associate(truth(55.0), CAM, lights, det) == [] and dict(m.tracks) == {}


def test_track_kept_while_estimate_drifts_beyond_the_gate(two_lights):
    rng = np.random.default_rng(6)
    xs = np.arange(0.0, 20.0, 1.0)
    # the estimate drifts 0.25 m and 0.6° left per frame: after 10 frames far beyond the gate
    est = lambda k, x: estimate(x, lateral=0.25 * k, yaw_deg=0.6 * k)  # noqa: E731
    index_lights = two_lights.lights
    frames = drive(two_lights, LightMatcher(), xs, rng, estimate_of=est, lights_of=index_lights)
    for x, assoc, owner, _ in frames:
        assert pairs(assoc, owner) == {A: A, B: B}, x
    # without the tracks the last frame finds nothing right
    x = xs[-1]
    det, owner = scripted(truth(x), index_lights, rng)
    fresh = pairs(LightMatcher().associate(est(len(xs) - 1, x), CAM, index_lights, det), owner)
    assert fresh != {A: A, B: B}
    gate = association_gates(np.array([30.0]), FOCAL, MatcherConfig())[0]
    off = np.linalg.norm(reproj(est(len(xs) - 1, x), index_lights[0]) - reproj(truth(x), index_lights[0]))
    assert off > gate


def test_track_prediction_compensates_ego_motion_close_to_the_light(two_lights):
    """Near a light it moves ~30 px a frame: more than the track gate, so the prediction must
    follow the change of the reprojection (also across a missed frame)."""
    rng = np.random.default_rng(11)
    lights = two_lights.lights
    a = lights[0]
    move = np.linalg.norm(reproj(truth(38.0), a) - reproj(truth(36.0), a))
    assert move > MatcherConfig().track_gate_px
    m = LightMatcher()
    for x, show in ((36.0, {A, B}), (38.0, {A, B}), (40.0, {B}), (42.0, {A, B})):
        det, owner = scripted(truth(x), [t for t in lights if t.id in show], rng)
        assoc = m.associate(truth(x), CAM, lights, det)
        assert pairs(assoc, owner) == {i: i for i in show}, x
        assert all(s.tracked for s in assoc) == (x > 36.0)


def test_missed_detections_keep_the_track_up_to_max_missed(two_lights):
    rng = np.random.default_rng(7)
    cfg = MatcherConfig(max_missed=2)
    m = LightMatcher(cfg)
    lights = two_lights.lights
    a = lights[0]

    def frame(x, show):
        det, owner = scripted(truth(x), [t for t in lights if t.id in show], rng)
        return pairs(m.associate(truth(x), CAM, lights, det), owner)

    assert frame(0.0, {A, B}) == {A: A, B: B}
    for x in (1.0, 2.0):                      # A missed twice: still tracked
        assert frame(x, {B}) == {B: B}
        assert A in m.tracks
    det, owner = scripted(truth(3.0), lights, rng)
    assoc = m.associate(truth(3.0), CAM, lights, det)
    assert {x.light_id: x.tracked for x in assoc} == {A: True, B: True}
    for x in (4.0, 5.0, 6.0):                 # three misses: the third ends the track
        frame(x, {B})
    assert A not in m.tracks and B in m.tracks
    det, owner = scripted(truth(7.0), [a], rng)
    assoc = m.associate(truth(7.0), CAM, lights, det)
    assert [(x.light_id, x.tracked) for x in assoc] == [(A, False)]   # a new association


# 4. one-to-one ------------------------------------------------------------------------------

def test_two_lights_close_in_the_image_take_one_detection_each():
    rng = np.random.default_rng(8)
    # two heads on one pole, 0.6 m apart: ~6 px at 48 m
    index = MapIndex(build_map(light(A, 50.0, -4.5, 5.0), light(B, 50.0, -3.9, 5.0)))
    T = truth(0.0)
    lights = index.visible(T, CAM, 80.0).lights
    assert np.linalg.norm(reproj(T, lights[0]) - reproj(T, lights[1])) < 8.0
    det, owner = scripted(T, lights, rng, var=0.25)
    assoc = LightMatcher().associate(T, CAM, lights, det)
    assert len(assoc) == 2 and len({a.detection for a in assoc}) == 2
    assert pairs(assoc, owner) == {A: A, B: B}
    # one detection between them: only one light gets it
    det, owner = scripted(T, lights[:1], rng, var=0.25)
    assoc = LightMatcher().associate(T, CAM, lights, det)
    assert len(assoc) == 1 and assoc[0].detection == 0
    # and the same under tracking, frame after frame
    m = LightMatcher()
    for x in np.arange(0.0, 20.0, 2.0):
        det, owner = scripted(truth(x), lights, rng, var=0.25)
        assoc = m.associate(truth(x), CAM, lights, det)
        assert len({a.detection for a in assoc}) == len(assoc) == 2


def test_gated_assignment_beats_greedy_under_a_common_shift():
    lights = np.array([[0.0, 0.0], [20.0, 0.0]])
    dets = lights + [15.0, 0.0]                 # every detection shifted by 15 px
    cost = np.linalg.norm(lights[:, None] - dets[None], axis=2)
    r, c = gated_assignment(cost, 40.0)
    assert list(zip(r, c)) == [(0, 0), (1, 1)]
    r, c = gated_assignment(cost, 4.0)        # every pair outside the gate: nothing forced
    assert len(r) == 0
    r, c = gated_assignment(np.zeros((0, 3)), 10.0)
    assert len(r) == 0


# 5. centre variance -------------------------------------------------------------------------

def test_center_variance_from_box_edges():
    al = np.array([[1.0, 2.0, 3.0, 4.0]])
    ep = np.array([[0.5, 0.25, 1.0, 2.0]])
    # var_u = (var_x1 + var_x2)/4 = ((1 + .5) + (3 + 1))/4, var_v = ((2 + .25) + (4 + 2))/4
    expected = np.array([5.5 / 4.0, 8.25 / 4.0])
    np.testing.assert_allclose(box_center_variance(al + ep)[0], expected)
    T = truth(10.0)
    t = light(A, 50.0, -4.5, 5.0)
    uv = reproj(T, t)
    det = Detections(np.array([[uv[0] - 3, uv[1] - 8, uv[0] + 3, uv[1] + 8]]), al, ep, [0.9])
    (a,) = LightMatcher().associate(T, CAM, [t], det)
    np.testing.assert_allclose(a.center_var, expected)
    np.testing.assert_allclose(a.center, uv)


# 6. empty inputs, determinism ---------------------------------------------------------------

def test_empty_inputs(two_lights):
    rng = np.random.default_rng(9)
    T = truth(10.0)
    lights = two_lights.lights
    det, _ = scripted(T, lights, rng)
    m = LightMatcher()
    assert m.associate(T, CAM, lights, Detections()) == []
    assert m.associate(T, CAM, [], det) == []
    assert m.associate(T, CAM, (), Detections()) == []
    assert m.associate(T, CAM, [], Detections(), pose_sigma_px=5.0) == []
    assert len(m.associate(T, CAM, lights, det)) == 2
    assert m.associate(T, CAM, [], Detections()) == [] and dict(m.tracks) == {}
    m.associate(T, CAM, lights, det)
    m.reset()
    assert dict(m.tracks) == {}


def test_deterministic(two_lights):
    def run():
        rng = np.random.default_rng(10)
        est = lambda k, x: estimate(x, lateral=float(rng.normal(0, 0.3)))  # noqa: E731
        out = drive(two_lights, LightMatcher(), np.arange(0.0, 40.0, 2.0), rng, estimate_of=est)
        return [[(a.light_id, a.detection, a.tracked, *a.center) for a in f[1]] for f in out]

    assert run() == run()


def test_config_validation():
    with pytest.raises(ValueError):
        MatcherConfig(gate_px=0.0)
    with pytest.raises(ValueError):
        MatcherConfig(max_missed=-1)
    with pytest.raises(ValueError):
        LightMatcher().associate(truth(0.0), CAM, [light(A, 50.0, -4.5, 5.0)], Detections(),
                                 pose_sigma_px=np.ones(3))
