"""The streaming localizer on a short simulated drive with oracle perception."""

import dataclasses
import json

import numpy as np
import pytest

from sparseloc.backend.localizer import Localizer, LocalizerConfig
from sparseloc.costmap import CostMapConfig
from sparseloc.maps import MapIndex, TrafficLight
from sparseloc.run import localize_sequence
from sparseloc.sim.oracle import OraclePerception
from sparseloc.sim.city import CityConfig

CFG = LocalizerConfig(costmap_config=CostMapConfig(scale=0.5))


def test_oracle_localization_is_much_better_than_odometry(drive):
    seq, hd, index = drive
    loc = localize_sequence(seq, hd, OraclePerception(seq, index), CFG, progress=False)
    odo = localize_sequence(seq, hd, None, CFG, progress=False)
    assert loc.metrics["mae"]["lat"] < 0.3
    assert loc.metrics["mae"]["yaw"] < 0.6
    assert loc.metrics["mae"]["lat"] < 0.5 * odo.metrics["mae"]["lat"]
    assert np.all(np.isfinite(loc.covariances))
    assert loc.border_points.mean() > 50


def test_the_odometry_scale_is_estimated(drive):
    """The simulator's wheel odometry reads 1.5 % long (its scale_bias): the online scale must
    come out near 1 / 1.015 with the oracle's borders, and stay 1 when it is not estimated."""
    import json

    seq, hd, index = drive
    bias = json.loads((seq.root / "sparseloc_sim.json").read_text())["odometry_model"]["scale_bias"]
    res = localize_sequence(seq, hd, OraclePerception(seq, index), CFG, progress=False)
    assert res.odometry_scale.shape == (len(seq),) and res.odometry_scale[0] == pytest.approx(1.0, abs=0.01)
    assert res.odometry_scale[-1] == pytest.approx(1.0 / (1.0 + bias), abs=0.006)
    off = localize_sequence(seq, hd, OraclePerception(seq, index),
                            dataclasses.replace(CFG, estimate_scale=False), progress=False)
    assert off.odometry_scale is None
    assert off.metrics["mae"]["lon"] > res.metrics["mae"]["lon"]


def test_the_odometry_yaw_rate_bias_is_estimated(drive):
    """Odometry whose yaw rate reads 0.2 deg/s too far left: with the bias estimated its online
    value comes out near that and the yaw error falls; without, it is not estimated (None)."""
    from sparseloc.datasets import OdometryModel, emulate_odometry

    seq, hd, index = drive
    bias = np.radians(0.2)
    odo = emulate_odometry(seq.T_world_vehicle, seq.timestamps, OdometryModel(yaw_rate_bias=bias), seed=4)
    biased = dataclasses.replace(seq, odometry=odo)
    on = localize_sequence(biased, hd, OraclePerception(seq, index), dataclasses.replace(CFG, estimate_yaw_bias=True),
                           progress=False)
    off = localize_sequence(biased, hd, OraclePerception(seq, index), CFG, progress=False)
    assert off.odometry_yaw_bias is None and on.odometry_yaw_bias.shape == (len(seq),)
    assert on.odometry_yaw_bias[0] == 0.0
    late = on.odometry_yaw_bias[len(seq) // 2:]
    assert np.all(np.abs(late - bias) < 0.5 * bias), np.degrees(late)
    assert on.metrics["mae"]["yaw"] < off.metrics["mae"]["yaw"]


def test_lights_beyond_the_light_range_are_not_used(drive):
    seq, hd, index = drive
    near = localize_sequence(seq, hd, OraclePerception(seq, index), dataclasses.replace(CFG, light_range=1.0),
                             progress=False)
    assert near.lights.max() == 0
    far = localize_sequence(seq, hd, OraclePerception(seq, index), CFG, progress=False)
    if far.lights.max() == 0:
        pytest.skip("this short drive passes no traffic light")
    # a light is used only while it is within the range of the pose estimate
    d = np.array([min((np.linalg.norm(t.center[:2] - seq.T_world_vehicle[k][:2, 3]) for t in hd.traffic_lights.values()),
                      default=np.inf) for k in range(len(seq))])
    assert np.all(d[far.lights > 0] < CFG.light_range + 5.0)


def test_recovers_after_a_perception_blackout(drive):
    seq, hd, index = drive
    res = localize_sequence(seq, hd, OraclePerception(seq, index), CFG, progress=False, blackout=(8.0, 11.0))
    from sparseloc.geometry import pose_error

    e = pose_error(seq.T_world_vehicle, res.poses)
    t = seq.timestamps - seq.timestamps[0]
    dark = (t >= 8.0) & (t < 11.0)
    assert res.border_points[dark].sum() == 0          # nothing seen for 3 s
    after = (t >= 14.0) & (t < 20.0)
    assert np.abs(e.lat[after]).max() < 0.5            # back on track
    # the covariance grows in the dark and shrinks again
    sig_y = np.sqrt(res.covariances[:, 4, 4])
    k_dark_end = np.flatnonzero(dark)[-1]
    assert sig_y[k_dark_end] > sig_y[np.flatnonzero(dark)[0] - 1]
    assert sig_y[np.flatnonzero(after)[-1]] < sig_y[k_dark_end]


def test_a_wrong_light_in_the_map_is_refused_by_the_innovation_gate(drive):
    seq, hd, index = drive
    good = localize_sequence(seq, hd, OraclePerception(seq, index), CFG, progress=False)
    # move the light that the drive sees most 5 m sideways in the map (not in the images)
    seen = {}
    for k in range(len(seq)):
        for t in index.visible(seq.T_world_vehicle[k], seq.camera, 60.0).lights:
            seen[t.id] = seen.get(t.id, 0) + 1
    if not seen:
        pytest.skip("this short drive passes no traffic light")
    lid = max(seen, key=seen.get)
    t = hd.traffic_lights[lid]
    moved = dataclasses.replace(hd)
    moved.traffic_lights = dict(hd.traffic_lights)
    shift = np.array([-t.facing[1], t.facing[0], 0.0]) * 5.0
    moved.traffic_lights[lid] = TrafficLight(t.id, t.points + shift, t.height, t.facing, t.subtype)
    bad = localize_sequence(seq, moved, OraclePerception(seq, MapIndex(moved)), CFG, progress=False)
    assert bad.metrics["mae"]["lat"] <= 0.10
    assert bad.metrics["mae"]["lon"] <= 1.5 * good.metrics["mae"]["lon"]


def test_the_gate_refuses_a_light_far_from_its_prediction_and_then_drops_it(fixture_map):
    """One frame at a time on the fixture street: a detection 20 px beside the light's
    reprojection is inside the matcher's association gate but, with a pose known to a few
    centimetres, outside the innovation gate; three refusals in a row and the light is dropped."""
    from sparseloc.geometry import PinholeCamera, forward_camera_extrinsic
    from sparseloc.observation import Detections, PerceptionOutput

    cam = PinholeCamera.from_fov(640, 360, 70.0, forward_camera_extrinsic(1.6, 0.0, 1.5, np.radians(2.0)))
    light = fixture_map.traffic_lights[20]
    bg = np.stack([np.zeros((360, 640)), np.zeros((360, 640)), np.ones((360, 640))])

    def frame(T, offset_px):
        u, v = cam.project(light.center[None], T).uv[0] + np.array([offset_px, 0.0])
        det = Detections(np.array([[u - 3, v - 8, u + 3, v + 8]]), np.full((1, 4), 1.0), np.full((1, 4), 0.1),
                         np.array([0.9]))
        return PerceptionOutput(bg, np.full((360, 640), 0.05), det)

    tight = np.array([1e-3, 1e-3, 1e-3, 0.02, 0.02, 0.02])
    step = np.eye(4)
    step[0, 3] = 1.0
    for offset, accepted in ((0.0, True), (20.0, False)):
        loc = Localizer(fixture_map, cam, LocalizerConfig(ground_sigma=None), MapIndex(fixture_map))
        T = np.eye(4)
        T[:3, 3] = [-45.0, -1.75, 0.0]
        loc.initialize(0.0, T, tight)
        used, refused = [], []
        for k in range(6):
            est = loc.step(0.2 * k, frame(T, offset), step if k else None, tight if k else None)
            used.append(est.lights)
            refused.append(est.rejected_lights)
            T = T @ step
        if accepted:
            assert used == [1] * 6 and sum(refused) == 0
        else:
            assert used == [0] * 6 and refused == [1, 1, 1, 0, 0, 0]


def test_the_map_frame_is_the_sequences_with_or_without_map(drive, tmp_path):
    from click.testing import CliRunner

    from sparseloc.cli import main

    seq, _, _ = drive
    a = CliRunner().invoke(main, ["localize", "--sequence", str(seq.root), "--oracle", "--out", str(tmp_path / "a")])
    b = CliRunner().invoke(main, ["localize", "--sequence", str(seq.root), "--map", str(seq.map_path), "--oracle",
                                  "--out", str(tmp_path / "b")])
    assert a.exit_code == 0 and b.exit_code == 0, a.output + b.output
    ta, tb = np.loadtxt(tmp_path / "a" / "trajectory.tum"), np.loadtxt(tmp_path / "b" / "trajectory.tum")
    np.testing.assert_allclose(ta, tb, atol=1e-6)
    assert "extent" not in b.stderr          # the sequence's origin was used, nothing to say
    assert json.loads((tmp_path / "b" / "metrics.json").read_text())["frames_without_map"] == 0


def test_a_map_of_another_place_stops_before_the_first_frame(drive, tmp_path):
    from click.testing import CliRunner

    from sparseloc.cli import main
    from sparseloc.maps import write_lanelet2
    from sparseloc.sim.city import generate_city

    seq, hd, _ = drive
    other = write_lanelet2(generate_city(12345, CityConfig(blocks_x=3, blocks_y=3)).map, tmp_path / "other.osm")
    r = CliRunner().invoke(main, ["localize", "--sequence", str(seq.root), "--map", str(other), "--oracle",
                                  "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert "is outside the map" in r.output and "--origin" in r.output
    assert not (tmp_path / "o").exists()
    # the same map read about an origin 1 km away: also outside
    o = seq.map_origin
    r = CliRunner().invoke(main, ["localize", "--sequence", str(seq.root), "--oracle", "--origin", str(o.lat + 0.009),
                                  str(o.lon), str(o.alt), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "is outside the map" in r.output


def test_frames_without_a_map_factor_are_counted_and_said(drive, capsys):
    seq, hd, index = drive
    res = localize_sequence(seq, hd, OraclePerception(seq, index), CFG, progress=False, blackout=(2.0, 1e9))
    n_dark = int(np.sum(seq.timestamps - seq.timestamps[0] >= 2.0))
    assert res.frames_without_map == n_dark
    assert "added no lane border or traffic light" in capsys.readouterr().err


def test_an_interrupted_localize_writes_what_it_has(drive, tmp_path, monkeypatch):
    from click.testing import CliRunner

    from sparseloc.cli import main
    from sparseloc.sim import oracle

    seq, _, _ = drive
    orig = oracle.OraclePerception.__call__

    def stop_at_20(self, k, path):
        if k == 20:
            raise KeyboardInterrupt
        return orig(self, k, path)

    monkeypatch.setattr(oracle.OraclePerception, "__call__", stop_at_20)
    r = CliRunner().invoke(main, ["localize", "--sequence", str(seq.root), "--oracle", "--out", str(tmp_path / "o")])
    assert r.exit_code == 130
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["interrupted"] is True and m["stopped_at_frame"] == 20 and m["frames"] == 20
    assert len(np.loadtxt(tmp_path / "o" / "trajectory.tum")) == 20


def test_empty_frames_and_bad_inputs(drive):
    seq, hd, index = drive
    loc = Localizer(hd, seq.camera, CFG, index)
    with pytest.raises(RuntimeError, match="initialize"):
        loc.step(0.0, None, None)
    loc.initialize(seq.timestamps[0], seq.T_world_vehicle[0])
    est = loc.step(seq.timestamps[0], None, None)                 # no perception at all
    assert np.all(np.isfinite(est.pose)) and est.border_points == 0
    from sparseloc.observation import Detections, PerceptionOutput

    empty = PerceptionOutput(np.stack([np.zeros((360, 640)), np.zeros((360, 640)), np.ones((360, 640))]),
                             np.full((360, 640), 0.05), Detections())
    est = loc.step(seq.timestamps[1], empty, np.eye(4))            # all background: no borders
    assert est.border_points == 0 and est.lights == 0
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="odometry"):
        loc.step(seq.timestamps[2], None, bad)
    small = PerceptionOutput(np.ones((3, 180, 320)) / 3, np.ones((180, 320)))
    with pytest.raises(ValueError, match="320x180"):
        loc.step(seq.timestamps[3], small, np.eye(4))


def test_localize_cli_metrics_agree_with_evo(drive, tmp_path):
    import json

    from click.testing import CliRunner
    from evo.core import metrics, sync
    from evo.tools import file_interface

    from sparseloc.cli import main

    seq, hd, index = drive
    out = tmp_path / "loc"
    r = CliRunner().invoke(main, ["localize", "--sequence", str(seq.root), "--oracle", "--out", str(out)])
    assert r.exit_code == 0, r.output
    m = json.loads((out / "metrics.json").read_text())
    for key in ("rmse", "mae"):
        assert set(m[key]) == {"lon", "lat", "z", "yaw", "pitch", "roll"}
    assert m["frames"] == len(seq) and m["max_lat"] >= m["mae"]["lat"]
    ref = file_interface.read_tum_trajectory_file(str(out / "groundtruth.tum"))
    est = file_interface.read_tum_trajectory_file(str(out / "trajectory.tum"))
    ref, est = sync.associate_trajectories(ref, est)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    evo_rmse = ape.get_statistic(metrics.StatisticsType.rmse)
    ours = np.sqrt(m["rmse"]["lon"] ** 2 + m["rmse"]["lat"] ** 2 + m["rmse"]["z"] ** 2)
    assert evo_rmse == pytest.approx(ours, rel=1e-6)
    rot = metrics.APE(metrics.PoseRelation.rotation_angle_deg)
    rot.process_data((ref, est))
    # the rotation angle bounds each Euler component of small errors
    assert rot.get_statistic(metrics.StatisticsType.max) >= max(m["mae"]["yaw"], m["mae"]["pitch"]) - 1e-9
    assert (out / "errors.png").stat().st_size > 10_000
    # estimates.csv is plain numbers: its times are the trajectory's, its sigmas positive
    tab = np.genfromtxt(out / "estimates.csv", delimiter=",", names=True)
    assert np.isfinite(tab["t"]).all()
    np.testing.assert_allclose(tab["t"], est.timestamps, atol=1e-6)
    assert (tab["sigma_y"] > 0).all() and (tab["border_points"] >= 0).all()
    assert np.all(np.abs(tab["odometry_scale"] - 1.0) < 0.05)
    assert np.isnan(tab["odometry_yaw_bias"]).all()   # not estimated without --yaw-bias
    # --no-ground drops the road-surface factor: the same run as the API without it
    r = CliRunner().invoke(main, ["localize", "--sequence", str(seq.root), "--oracle", "--no-ground",
                                  "--out", str(tmp_path / "loc2")])
    assert r.exit_code == 0, r.output
    m2 = json.loads((tmp_path / "loc2" / "metrics.json").read_text())
    api = localize_sequence(seq, hd, OraclePerception(seq, index), LocalizerConfig(ground_sigma=None),
                            progress=False)
    assert m2["mae"]["z"] == pytest.approx(api.metrics["mae"]["z"], rel=1e-6)
    assert m2["mae"]["z"] != pytest.approx(m["mae"]["z"], rel=1e-3)
    # --yaw-bias estimates the odometry's yaw-rate bias: the API's value lands in estimates.csv
    r = CliRunner().invoke(main, ["localize", "--sequence", str(seq.root), "--oracle", "--yaw-bias",
                                  "--out", str(tmp_path / "loc3")])
    assert r.exit_code == 0, r.output
    tab3 = np.genfromtxt(tmp_path / "loc3" / "estimates.csv", delimiter=",", names=True)
    api = localize_sequence(seq, hd, OraclePerception(seq, index), LocalizerConfig(estimate_yaw_bias=True),
                            progress=False)
    np.testing.assert_allclose(tab3["odometry_yaw_bias"], api.odometry_yaw_bias, rtol=1e-5, atol=1e-12)
    assert np.all(np.abs(tab3["odometry_yaw_bias"]) < np.radians(0.5))


def test_localize_cli_bad_inputs(drive, tmp_path):
    from click.testing import CliRunner

    from sparseloc.cli import main

    seq, _, _ = drive
    r = CliRunner().invoke(main, ["localize", "--sequence", str(tmp_path / "nope"), "--oracle", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "error:" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(main, ["localize", "--sequence", str(seq.root), "--oracle", "--checkpoint", "x.pt",
                                  "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "--oracle or --checkpoint" in r.output
    r = CliRunner().invoke(main, ["localize", "--sequence", str(seq.root), "--checkpoint",
                                  str(tmp_path / "missing.pt"), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "missing.pt" in r.output and "Traceback" not in r.output
    empty = tmp_path / "empty.osm"
    empty.write_text("")
    r = CliRunner().invoke(main, ["localize", "--sequence", str(seq.root), "--map", str(empty), "--oracle",
                                  "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "file is empty" in r.output


def test_sequence_without_odometry_gets_it_emulated(drive, tmp_path):
    import shutil

    from click.testing import CliRunner

    from sparseloc.cli import main

    seq, _, _ = drive
    copy = tmp_path / "noodo"
    shutil.copytree(seq.root, copy)
    (copy / "odometry.txt").unlink()
    r = CliRunner().invoke(main, ["localize", "--sequence", str(copy), "--oracle", "--out", str(tmp_path / "o")])
    assert r.exit_code == 0, r.output
    assert "emulated it from the ground-truth poses" in r.output
    import json

    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["odometry_emulated"] is True and m["mae"]["lat"] < 0.3


def test_dead_reckoning_composes_the_measured_steps(drive):
    from sparseloc.datasets.odometry import read_odometry
    from sparseloc.run import dead_reckoning, initial_pose

    seq, _, _ = drive
    res = dead_reckoning(seq, seed=4)
    T0, _ = initial_pose(seq, seed=4)
    assert np.allclose(res.poses[0], T0)
    odo = read_odometry(seq.root / "odometry.txt")
    by_end = {round(float(t), 6): d for t, d in zip(odo.t_to, odo.deltas)}
    for k in range(1, len(seq)):
        step = np.linalg.solve(res.poses[k - 1], res.poses[k])
        assert np.allclose(step, by_end[round(float(seq.timestamps[k]), 6)], atol=1e-9)
    # odometry alone drifts: worse than the oracle-driven pose graph is tested above; here it
    # must at least not be the ground truth
    assert res.metrics["mae"]["lon"] > 0.0


def test_the_road_surface_factor_holds_height_and_tilt_to_the_map(drive):
    seq, hd, index = drive
    off = localize_sequence(seq, hd, None, dataclasses.replace(CFG, ground_sigma=None), progress=False)
    on = localize_sequence(seq, hd, None, CFG, progress=False)
    # odometry alone drifts in height; the map's road plane does not
    assert on.metrics["mae"]["z"] < 0.05
    assert on.metrics["mae"]["z"] < 0.3 * off.metrics["mae"]["z"]
    assert on.metrics["mae"]["pitch"] < off.metrics["mae"]["pitch"]
    with pytest.raises(ValueError, match="ground_sigma"):
        LocalizerConfig(ground_sigma=(0.01, 0.0, 0.05))


def test_single_image_with_the_road_plane_pins_height_and_pitch(drive):
    """The road-surface factor in a single-image alignment: from starts off by ±0.3 m and ±3°
    the height and pitch come out on the map's road (lane borders alone pin them weakly)."""
    from sparseloc.backend.localizer import localize_single_frame
    from sparseloc.experiments.single_frame import perturbations, prior_sigma_for
    from sparseloc.geometry import pose_error
    from sparseloc.sim.oracle import OraclePerception

    seq, hd, index = drive
    orc = OraclePerception(seq, index, seed=0)
    ks = np.linspace(5, len(seq) - 5, 8).round().astype(int)
    D = perturbations(len(ks), 0.3, 3.0, seed=4)
    prior = prior_sigma_for(0.3, 3.0)
    err = {False: [], True: []}
    for i, k in enumerate(ks):
        per = orc(int(k), seq.images[k])
        T_gt = seq.T_world_vehicle[k]
        for ground in (False, True):
            T, _, n = localize_single_frame(index, seq.camera, per, T_gt @ D[i], CFG, prior_sigma=prior,
                                            ground=ground)
            assert n > 0
            err[ground].append(np.abs(pose_error(T_gt, T).as_array(degrees=True)))
    off, on = np.mean(err[False], axis=0), np.mean(err[True], axis=0)
    assert on[2] < 0.06 and on[2] < 0.5 * off[2]          # z, m
    assert on[4] < 0.6 and on[4] < off[4]                 # pitch, °
    # without a ground_sigma the option does nothing
    T1, _, _ = localize_single_frame(index, seq.camera, per, T_gt @ D[-1],
                                     dataclasses.replace(CFG, ground_sigma=None), prior_sigma=prior, ground=True)
    T2, _, _ = localize_single_frame(index, seq.camera, per, T_gt @ D[-1],
                                     dataclasses.replace(CFG, ground_sigma=None), prior_sigma=prior)
    assert np.allclose(T1, T2)


def test_an_unusable_frame_stops_the_run_after_writing_the_frames_before_or_is_skipped(drive, tmp_path):
    import json
    import shutil

    from click.testing import CliRunner

    from sparseloc.cli import main
    from sparseloc.evaluation import read_tum

    seq, hd, index = drive
    bad = 30
    copy = tmp_path / "bad"
    shutil.copytree(seq.root, copy)
    label = copy / "groundtruth" / "drivable" / f"{bad:06d}.png"
    label.write_bytes(b"not a png")
    # without --skip-bad-frames: a clear error naming the file, and frames 0..29 written
    out = tmp_path / "stopped"
    r = CliRunner().invoke(main, ["localize", "--sequence", str(copy), "--oracle", "--out", str(out)])
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert str(label) in r.output and f"frame {bad}" in r.output and "--skip-bad-frames" in r.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == bad and m["stopped_at_frame"] == bad and str(label) in m["error"]
    t, poses = read_tum(out / "trajectory.tum")
    assert len(t) == bad and len(read_tum(out / "groundtruth.tum")[0]) == bad
    # they are the frames an intact run computes (the run is deterministic up to the bad frame)
    full = localize_sequence(seq, hd, OraclePerception(seq, index), LocalizerConfig(), progress=False)
    np.testing.assert_allclose(poses, full.poses[:bad], atol=1e-6)
    # with it: the frame is localized by odometry alone, named in a warning and in metrics.json
    out = tmp_path / "skipped"
    r = CliRunner().invoke(main, ["localize", "--sequence", str(copy), "--oracle", "--skip-bad-frames",
                                  "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert f"frame {bad} skipped" in r.output and str(label) in r.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == len(seq) and m["skipped_frames"] == [bad] and m["mae"]["lat"] < 0.3
    rows = (out / "estimates.csv").read_text().splitlines()[1:]
    assert rows[bad].split(",")[1] == "0" and int(rows[bad - 1].split(",")[1]) > 0
    t, poses = read_tum(out / "trajectory.tum")
    assert len(t) == len(seq) and np.all(np.isfinite(poses))
    np.testing.assert_allclose(poses[:bad], full.poses[:bad], atol=1e-6)
    # an unusable first frame leaves nothing to write
    first = copy / "groundtruth" / "drivable" / f"{0:06d}.png"
    first.write_bytes(b"")
    out = tmp_path / "first"
    r = CliRunner().invoke(main, ["localize", "--sequence", str(copy), "--oracle", "--out", str(out)])
    assert r.exit_code == 2 and str(first) in r.output and not out.exists()


@pytest.mark.parametrize("hw", [(360, 640), (181, 321), (7, 9)])
def test_road_distance_is_the_transform_of_the_nearest_resized_mask(hw):
    # the occlusion filter's distance grid compares only the pixels OpenCV's nearest-neighbour
    # resize keeps; it must equal resizing the full-resolution drivable mask itself
    import cv2

    from sparseloc.backend.occlusion import road_distance
    from sparseloc.observation import PerceptionOutput

    h, w = hw
    rng = np.random.default_rng(h)
    logits = rng.normal(size=(3, h, w)).astype(np.float32)
    logits[2, : h // 2] += 2.0   # sky-like top, drivable bottom
    probs = np.exp(logits) / np.exp(logits).sum(0)
    per = PerceptionOutput(probs, np.full((h, w), 0.1, np.float32))
    lane = (per.probs[0] + per.probs[1]) > per.probs[2]
    small = cv2.resize(lane.astype(np.uint8), (max(1, round(w * 0.5)), max(1, round(h * 0.5))),
                       interpolation=cv2.INTER_NEAREST)
    want = cv2.distanceTransform((1 - small).astype(np.uint8), cv2.DIST_L2, 3)
    got, scale = road_distance(per)
    assert scale == 0.5
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("seed", range(4))
def test_occlusion_filter_on_a_box_equals_the_whole_image(seed):
    # on_road transforms only the box around the points, grown by the farthest pixel that can
    # count; the test must be that of the distance over the whole image
    import cv2

    from sparseloc.backend.occlusion import on_road, road_distance
    from sparseloc.observation import PerceptionOutput

    rng = np.random.default_rng(seed)
    h, w = 360, 640
    blobs = cv2.GaussianBlur(rng.normal(size=(h, w)).astype(np.float32), (0, 0), 6.0)
    probs = np.stack([np.where(blobs > 0.08, 0.8, 0.1), np.full((h, w), 0.05),
                      np.where(blobs > 0.08, 0.15, 0.85)]).astype(np.float32)
    per = PerceptionOutput(probs, np.full((h, w), 0.1, np.float32))
    uv = np.column_stack([rng.uniform(100, 500, 300), rng.uniform(200, 359, 300)])
    full, sc = road_distance(per)
    iu = np.clip(np.round(uv[:, 0] * sc).astype(int), 0, full.shape[1] - 1)
    iv = np.clip(np.round(uv[:, 1] * sc).astype(int), 0, full.shape[0] - 1)
    for max_px in (3.0, 10.0, 16.0):
        want = full[iv, iu] <= max_px * sc
        assert 0 < want.sum() < len(want)
        np.testing.assert_array_equal(on_road(uv, per, max_px), want)
