import numpy as np
import pytest

from sparseloc.geometry import as_pose3, pose_error, rot_to_ypr
from sparseloc.sim.city import CityConfig, generate_city
from sparseloc.sim.drive import FRONT_OVERHANG, DriveConfig, simulate_drive
from sparseloc.sim.lanegraph import LaneGraph
from sparseloc.datasets import OdometryModel, emulate_odometry, integrate
from sparseloc.sim.signals import SignalPlan


@pytest.fixture(scope="module")
def world():
    return generate_city(5, CityConfig(blocks_x=4, blocks_y=4))


@pytest.fixture(scope="module")
def drive(world):
    return simulate_drive(world, seed=2, config=DriveConfig(length_m=1200.0, fps=5.0))


def test_length_rate_and_determinism(world, drive):
    steps = np.linalg.norm(np.diff(drive.poses[:, :2, 3], axis=0), axis=1)
    assert steps.sum() == pytest.approx(1200.0, rel=0.02)
    np.testing.assert_allclose(np.diff(drive.timestamps), 0.2, atol=1e-6)
    again = simulate_drive(world, seed=2, config=DriveConfig(length_m=1200.0, fps=5.0))
    np.testing.assert_array_equal(again.poses, drive.poses)
    other = simulate_drive(world, seed=3, config=DriveConfig(length_m=1200.0, fps=5.0))
    assert not np.allclose(other.poses[-1], drive.poses[-1])


def test_speed_profile_and_stops_at_red_lights(world, drive):
    assert drive.speed.min() >= 0 and drive.speed.max() <= 14.0 + 1e-6
    stopped = drive.speed < 0.05
    assert stopped.any()
    plan = SignalPlan(world.map, seed=world.seed)
    # every stop is at a regulated lanelet whose light is not green, with the bumper at the line
    for k in np.flatnonzero(stopped)[::5]:
        lid = int(drive.lanelet[k])
        rules = world.map.lanelets[lid].regulatory
        assert rules, f"stopped at frame {k} on unregulated lanelet {lid}"
        assert plan.rule_state(rules[0], drive.timestamps[k]) != "G" or \
            plan.rule_state(rules[0], drive.timestamps[k] - 1.0) != "G"
        stop = world.map.lines[world.map.rules[rules[0]].stop_line].points
        bumper = drive.poses[k, :2, 3] + FRONT_OVERHANG * drive.poses[k, :2, 0]
        # distance from the bumper to the stop line segment
        a, b = stop[0, :2], stop[-1, :2]
        t = np.clip(np.dot(bumper - a, b - a) / np.dot(b - a, b - a), 0, 1)
        assert np.linalg.norm(bumper - (a + t * (b - a))) < 3.0


def test_route_turns_and_changes_lanes(world):
    g = LaneGraph(world.map)
    d = simulate_drive(world, seed=7, config=DriveConfig(length_m=2000.0, lane_change_prob=0.8), graph=g)
    yaw = np.unwrap(rot_to_ypr(d.poses[:, :3, :3])[:, 0])
    assert np.ptp(yaw) > np.radians(80)  # turned at least once
    changes = [(a, b) for a, b in zip(d.lanelet[:-1], d.lanelet[1:]) if a != b and
               b in (g.neighbour(int(a), "left"), g.neighbour(int(a), "right"))]
    assert changes
    for k in range(0, len(d), 7):
        assert int(d.lanelet[k]) in d.direct[k]


def test_pose_follows_the_road_surface(world, drive):
    P = drive.poses
    z = world.terrain.height(P[:, 0, 3], P[:, 1, 3])
    np.testing.assert_allclose(P[:, 2, 3], z, atol=1e-9)
    gx, gy = world.terrain.gradient(P[:, 0, 3], P[:, 1, 3])
    ypr = rot_to_ypr(P[:, :3, :3])
    along = gx * np.cos(ypr[:, 0]) + gy * np.sin(ypr[:, 0])
    steady = np.abs(drive.accel) < 0.05
    # uphill (along > 0) means the nose is up: negative pitch (ZYX, y to the left)
    # (the suspension lags the acceleration a little: allow a few transients)
    dev = np.abs(ypr[steady, 1] + np.arctan(along[steady]))
    assert np.percentile(dev, 95) < np.radians(0.15)
    assert np.abs(np.degrees(ypr[:, 1:])).max() < 6.0


def test_odometry_without_noise_is_the_true_motion(drive):
    quiet = OdometryModel(alpha=(0,) * 6, scale_bias=0, yaw_rate_bias=0, sigma_z=0, sigma_pitch=0,
                          sigma_roll=0)
    odo = emulate_odometry(drive.poses, drive.timestamps, quiet, seed=0)
    # independent: GTSAM's between() of consecutive poses
    for k in range(0, len(odo), 37):
        true = as_pose3(drive.poses[k]).between(as_pose3(drive.poses[k + 1]))
        # the velocity motion model moves on a circular arc: up to ~1 cm off the true path where
        # the curvature changes within a step
        np.testing.assert_allclose(odo.deltas[k][:3, :3], true.rotation().matrix(), atol=1e-9)
        np.testing.assert_allclose(odo.deltas[k][:3, 3], true.translation(), atol=1e-2)
    dr = integrate(odo, drive.poses[0])
    assert np.abs(dr[:, :3, 3] - drive.poses[:, :3, 3]).max() < 0.2   # over 1.2 km


def test_odometry_drift_matches_the_model(drive):
    odo = emulate_odometry(drive.poses, drive.timestamps, OdometryModel(), seed=1)
    true_len = np.linalg.norm(np.diff(drive.poses[:, :3, 3], axis=0), axis=1).sum()
    meas_len = np.linalg.norm(odo.deltas[:, :3, 3], axis=1).sum()
    assert meas_len / true_len - 1 == pytest.approx(0.015, abs=0.004)   # 1.5 % scale drift
    err = pose_error(drive.poses[-1], integrate(odo, drive.poses[0])[-1])
    assert abs(err.yaw) > 0  # drifts in yaw too
    assert odo.sigma.shape == (6,) and np.all(odo.sigma > 0)


def test_odometry_random_part_has_the_model_variance(drive):
    model = OdometryModel(alpha=(1e-3, 0, 0, 0, 0, 0), scale_bias=0, yaw_rate_bias=0)
    vs = []
    for seed in range(40):
        odo = emulate_odometry(drive.poses, drive.timestamps, model, seed=seed)
        vs.append(np.linalg.norm(odo.deltas[:, :2, 3], axis=1))
    vs = np.array(vs) / 0.2
    mean_v = vs.mean(axis=0)
    moving = mean_v > 5.0
    ratio = vs.std(axis=0)[moving] / (np.sqrt(1e-3) * mean_v[moving])
    assert np.median(ratio) == pytest.approx(1.0, abs=0.15)


def test_odometry_rejects_bad_input(drive):
    P = drive.poses.copy()
    P[3, 0, 3] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        emulate_odometry(P, drive.timestamps)
    with pytest.raises(ValueError, match="increasing"):
        emulate_odometry(drive.poses, drive.timestamps[::-1])
    with pytest.raises(ValueError):
        DriveConfig(length_m=-1)


def test_light_weighted_sampling_favours_frames_with_lights_in_view(world, drive):
    from sparseloc.maps import MapIndex
    from sparseloc.sim.pipeline import CameraConfig, lights_in_view, sample_frames

    cam = CameraConfig().camera()
    n = lights_in_view(drive, world.map, cam)
    # independent count: lights facing the camera whose centre projects into the image ≤ 80 m
    index = MapIndex(world.map)
    k = int(np.argmax(n))
    assert n[k] == len(index.visible(drive.poses[k], cam, max_range=80.0).lights) > 0
    assert 0 < np.count_nonzero(n) < len(n)
    uniform = [n[sample_frames(drive, world.map, cam, 60, 0.0, np.random.default_rng(s))].mean() for s in range(20)]
    weighted = [n[sample_frames(drive, world.map, cam, 60, 5.0, np.random.default_rng(s))].mean() for s in range(20)]
    assert np.mean(weighted) > 1.5 * np.mean(uniform)
    f = sample_frames(drive, world.map, cam, 60, 5.0, np.random.default_rng(0))
    assert len(np.unique(f)) == 60 and np.all(np.diff(f) > 0)
    assert np.array_equal(f, sample_frames(drive, world.map, cam, 60, 5.0, np.random.default_rng(0)))
