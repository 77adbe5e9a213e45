"""Lyft L5 perception format: our writer, our reader, and the official SDK as an outside check."""

from __future__ import annotations

import hashlib
import json
import random
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from sparseloc.datasets import Odometry, read_lyft_sequence, read_odometry
from sparseloc.datasets.lyft import TABLE_NAMES, list_scenes
from sparseloc.errors import InputError
from sparseloc.geometry import PinholeCamera, forward_camera_extrinsic, inverse, matrices_from_xyz_ypr
from sparseloc.maps import GeoOrigin
from sparseloc.sim.lyft_writer import LyftWriter

ORIGIN = GeoOrigin(lat=48.9931, lon=8.4029, alt=112.0)
N_FRAMES, RATE = 60, 2.0
T0 = 1_557_858_039.302414  # a Lyft-like Unix time (s)


def _camera() -> PinholeCamera:
    K = np.array([[40.0, 0.0, 31.5], [0.0, 41.0, 23.25], [0.0, 0.0, 1.0]])
    return PinholeCamera(K, 64, 48, forward_camera_extrinsic(x=1.6, y=0.1, z=1.45, pitch_down=0.04))


def _trajectory(n: int = N_FRAMES) -> tuple[np.ndarray, np.ndarray]:
    """(n,) times (s) and (n,4,4) poses: a left curve with some pitch and roll, x, y > 0."""
    t = T0 + np.arange(n) / RATE
    s = np.arange(n) * 5.0 / RATE
    yaw = 0.02 * s
    x = 10.0 + 50.0 * np.sin(yaw)
    y = 20.0 + 50.0 * (1.0 - np.cos(yaw))
    z = 0.3 + 0.01 * s
    ypr = np.stack([yaw, 0.03 * np.sin(0.2 * s), 0.02 * np.cos(0.3 * s)], axis=1)
    return t, matrices_from_xyz_ypr(np.stack([x, y, z], axis=1), ypr)


def _jpeg(i: int) -> bytes:
    img = np.full((48, 64, 3), 40 + 3 * i % 200, np.uint8)
    cv2.putText(img, str(i), (5, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 1)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
    assert ok
    return buf.tobytes()


def _odometry(t: np.ndarray, T: np.ndarray) -> Odometry:
    D = inverse(T[:-1]) @ T[1:]
    return Odometry(t_from=t[:-1], t_to=t[1:], deltas=D, sigma=np.array([1e-3, 1e-3, 2e-3, 0.02, 0.01, 0.01]))


def write_drive(out: Path, *, close: bool = True, n: int = N_FRAMES, **kw) -> Path:
    t, T = _trajectory(n)
    w = LyftWriter(out, _camera(), map_origin=ORIGIN, scene_seconds=25.0, **kw)
    for i in range(n):
        w.add_frame(float(t[i]), T[i], _jpeg(i))
    if close:
        w.close(_odometry(t, T), odometry_model={"kind": "gaussian", "seed": 3})
    return out


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    return write_drive(tmp_path_factory.mktemp("lyft") / "drive")


@pytest.fixture
def drive_copy(drive, tmp_path) -> Path:
    return Path(shutil.copytree(drive, tmp_path / "copy"))


def _table(root: Path, name: str) -> list[dict]:
    return json.loads((root / "data" / f"{name}.json").read_text())


def _dump(root: Path, name: str, table) -> None:
    (root / "data" / f"{name}.json").write_text(json.dumps(table))


# --------------------------------------------------------------------------- the layout


def test_layout_has_every_table_images_and_raster(drive):
    for name in TABLE_NAMES:
        assert isinstance(_table(drive, name), list), name
    assert len(list((drive / "images").glob("*.jpeg"))) == N_FRAMES
    raster = cv2.imread(str(drive / "maps" / "map_raster.png"), cv2.IMREAD_UNCHANGED)
    assert raster is not None and raster.max() == 255
    assert (drive / "odometry.txt").is_file()
    log = _table(drive, "log")[0]
    assert log["map_origin"] == {"lat": ORIGIN.lat, "lon": ORIGIN.lon, "alt": ORIGIN.alt}
    assert log["map_file"] == "map.osm"
    sd = _table(drive, "sample_data")[0]
    assert set(sd) == {"token", "sample_token", "ego_pose_token", "calibrated_sensor_token",
                       "timestamp", "fileformat", "is_key_frame", "height", "width", "filename",
                       "prev", "next"}
    assert isinstance(sd["timestamp"], int) and sd["fileformat"] == "jpeg" and sd["is_key_frame"]
    assert (sd["width"], sd["height"]) == (64, 48)
    assert sd["filename"] == f"images/{sd['token']}.jpeg"
    assert len(sd["token"]) == 64 and int(sd["token"], 16) >= 0
    scenes = _table(drive, "scene")
    assert [s["nbr_samples"] for s in scenes] == [50, 10]
    assert _table(drive, "sensor") == [{"token": _table(drive, "sensor")[0]["token"],
                                        "channel": "CAM_FRONT", "modality": "camera"}]
    m = _table(drive, "map")[0]
    assert m["category"] == "semantic_prior" and m["log_tokens"] == [log["token"]]


def test_same_input_gives_identical_bytes(drive, tmp_path):
    other = write_drive(tmp_path / "again")

    def digest(root: Path) -> dict[str, str]:
        return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(root.rglob("*")) if p.is_file()}

    assert digest(other) == digest(drive)


# --------------------------------------------------------------------------- the SDK


def _sdk(root: Path):
    from lyft_dataset_sdk.lyftdataset import LyftDataset  # outside check, test-only dependency

    return LyftDataset(data_path=str(root), json_path=str(root / "data"), verbose=False)


def _sdk_matrix(record: dict) -> np.ndarray:
    from pyquaternion import Quaternion

    return Quaternion(record["rotation"]).transformation_matrix + np.pad(
        np.asarray(record["translation"], float)[:, None], ((0, 1), (3, 0)))


def test_sdk_loads_the_written_dataset(drive):
    lyft = _sdk(drive)
    assert (len(lyft.scene), len(lyft.sample), len(lyft.sample_data)) == (2, N_FRAMES, N_FRAMES)
    t, T = _trajectory()
    cam = _camera()
    # Walk every scene through the SDK's links: all frames, in time order.
    seen = []
    for scene in lyft.scene:
        tok, count = scene["first_sample_token"], 0
        while tok:
            sample = lyft.get("sample", tok)
            assert sample["scene_token"] == scene["token"]
            seen.append(lyft.get("sample_data", sample["data"]["CAM_FRONT"]))
            count += 1
            last, tok = tok, sample["next"]
        assert count == scene["nbr_samples"] and last == scene["last_sample_token"]
    assert [sd["timestamp"] for sd in seen] == [round(x * 1e6) for x in t]
    for i, sd in enumerate(seen):
        assert sd["channel"] == "CAM_FRONT" and sd["sensor_modality"] == "camera"
        ego = lyft.get("ego_pose", sd["ego_pose_token"])
        np.testing.assert_allclose(ego["translation"], T[i, :3, 3], rtol=0, atol=1e-12)
        np.testing.assert_allclose(_sdk_matrix(ego), T[i], rtol=0, atol=1e-12)
        cs = lyft.get("calibrated_sensor", sd["calibrated_sensor_token"])
        np.testing.assert_array_equal(np.array(cs["camera_intrinsic"]), cam.K)
        np.testing.assert_allclose(_sdk_matrix(cs), cam.T_vehicle_camera.matrix(), rtol=0, atol=1e-12)
        path = lyft.get_sample_data_path(sd["token"])
        assert path.is_file() and path.read_bytes() == _jpeg(i)
    # The raster follows the SDK's map-mask convention: the ego path lies on the foreground.
    mask = lyft.get("map", lyft.log[0]["map_token"])["mask"]
    assert mask.is_on_mask(T[:, 0, 3], T[:, 1, 3]).all()
    beside = T[:, :2, 3] + 8.0 * T[:, :2, 1]  # 8 m to the left of the path
    assert not mask.is_on_mask(beside[:, 0], beside[:, 1]).any()


def test_reader_agrees_with_the_sdk(drive):
    lyft = _sdk(drive)
    seq = read_lyft_sequence(drive)
    by_time = {sd["timestamp"]: sd for sd in lyft.sample_data}
    assert len(seq) == N_FRAMES and len(by_time) == N_FRAMES
    for i in range(len(seq)):
        sd = by_time[round(seq.timestamps[i] * 1e6)]
        np.testing.assert_allclose(seq.T_world_vehicle[i], _sdk_matrix(lyft.get("ego_pose", sd["ego_pose_token"])),
                                   rtol=0, atol=1e-12)
        assert seq.images[i] == Path(lyft.get_sample_data_path(sd["token"]))
        cs = lyft.get("calibrated_sensor", sd["calibrated_sensor_token"])
        np.testing.assert_array_equal(seq.camera.K, np.array(cs["camera_intrinsic"]))
        np.testing.assert_allclose(seq.camera.T_vehicle_camera.matrix(), _sdk_matrix(cs), rtol=0, atol=1e-12)
    assert (seq.camera.width, seq.camera.height) == (64, 48)


# --------------------------------------------------------------------------- our reader


def test_sequence_is_ordered_complete_and_has_two_scenes(drive):
    t, T = _trajectory()
    seq = read_lyft_sequence(drive)
    np.testing.assert_allclose(seq.timestamps, t, rtol=0, atol=1e-6)
    assert np.all(np.diff(seq.timestamps) > 0)
    np.testing.assert_allclose(seq.T_world_vehicle, T, rtol=0, atol=1e-12)
    assert seq.scene.tolist() == [0] * 50 + [1] * 10
    assert all(p.is_absolute() and p.is_file() for p in seq.images)
    assert seq.images[7].read_bytes() == _jpeg(7)
    assert seq.map_origin == ORIGIN
    assert seq.map_path is None  # no map.osm written beside it
    assert seq.root == drive.absolute()
    # odometry on the frames' microsecond grid: its times are frame times exactly
    odom = seq.odometry
    assert odom is not None and len(odom) == N_FRAMES - 1
    np.testing.assert_array_equal(odom.t_from, seq.timestamps[:-1])
    np.testing.assert_array_equal(odom.t_to, seq.timestamps[1:])
    np.testing.assert_allclose(odom.deltas, inverse(T[:-1]) @ T[1:], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(odom.sigma, [1e-3, 1e-3, 2e-3, 0.02, 0.01, 0.01])
    assert list_scenes(drive) == ["sim-log-scene-0000", "sim-log-scene-0001"]


def test_scene_choice_and_map_path(drive_copy):
    (drive_copy / "map.osm").write_text("<osm/>")
    seq = read_lyft_sequence(drive_copy, scenes=["sim-log-scene-0001"])
    assert len(seq) == 10 and seq.scene.tolist() == [0] * 10
    assert seq.map_path == drive_copy.absolute() / "map.osm"
    both = read_lyft_sequence(drive_copy, scenes=["sim-log-scene-0001", "sim-log-scene-0000"])
    assert both.scene.tolist() == [0] * 50 + [1] * 10  # ordered by time, whatever the order asked


def test_shuffled_tables_still_stitch(drive_copy):
    rng = random.Random(5)
    for name in TABLE_NAMES:
        table = _table(drive_copy, name)
        rng.shuffle(table)
        _dump(drive_copy, name, table)
    t, T = _trajectory()
    seq = read_lyft_sequence(drive_copy)
    np.testing.assert_allclose(seq.timestamps, t, rtol=0, atol=1e-6)
    np.testing.assert_allclose(seq.T_world_vehicle, T, rtol=0, atol=1e-12)
    assert seq.scene.tolist() == [0] * 50 + [1] * 10
    assert [p.read_bytes() for p in seq.images[:3]] == [_jpeg(i) for i in range(3)]


def test_real_like_dataset_with_other_sensors_and_logs(drive_copy):
    """Several channels, lidar, annotations, a second log, float timestamps: only CAM_FRONT is read."""
    d = drive_copy
    sensors, calibs, sds, egos = (_table(d, n) for n in ("sensor", "calibrated_sensor", "sample_data", "ego_pose"))
    sensors += [{"token": "lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
                {"token": "left", "channel": "CAM_FRONT_LEFT", "modality": "camera"}]
    calibs += [{"token": "c-lidar", "sensor_token": "lidar", "translation": [1, 0, 2], "rotation": [1, 0, 0, 0],
                "camera_intrinsic": []},
               {"token": "c-left", "sensor_token": "left", "translation": [1, 0.5, 1.5],
                "rotation": [0.5, -0.5, 0.5, -0.5], "camera_intrinsic": [[30, 0, 32], [0, 30, 24], [0, 0, 1]]}]
    extra = []
    for sd in sds[:20]:
        extra.append({**sd, "token": sd["token"] + "-l", "calibrated_sensor_token": "c-lidar",
                      "fileformat": "bin", "filename": "lidar/none.bin", "width": 0, "height": 0,
                      "timestamp": sd["timestamp"] + 0.4})
        extra.append({**sd, "token": sd["token"] + "-c", "calibrated_sensor_token": "c-left",
                      "filename": "images/missing-left.jpeg", "timestamp": sd["timestamp"] + 0.7})
    for sd in sds:
        sd["timestamp"] = float(sd["timestamp"]) + 0.25  # real Lyft stores float microseconds
    _dump(d, "sensor", sensors)
    _dump(d, "calibrated_sensor", calibs)
    _dump(d, "sample_data", extra + sds)
    logs, scenes = _table(d, "log"), _table(d, "scene")
    logs.append({"token": "log2", "logfile": "", "vehicle": "a101", "date_captured": "2019-05-14",
                 "location": "Palo Alto"})
    scenes.append({"token": "scene-x", "name": "host-a101-lidar0-1", "description": "", "log_token": "log2",
                   "nbr_samples": 0, "first_sample_token": "", "last_sample_token": ""})
    _dump(d, "log", logs)
    _dump(d, "scene", scenes)
    _dump(d, "sample_annotation", [{"token": "ann", "sample_token": sds[0]["sample_token"]}])
    seq = read_lyft_sequence(d)
    assert len(seq) == N_FRAMES and seq.scene.tolist() == [0] * 50 + [1] * 10
    np.testing.assert_allclose(seq.timestamps, _trajectory()[0] + 0.25e-6, rtol=0, atol=1e-6)
    assert list_scenes(d) == ["sim-log-scene-0000", "sim-log-scene-0001"]
    with pytest.raises(InputError, match="missing-left"):
        read_lyft_sequence(d, channel="CAM_FRONT_LEFT")


# --------------------------------------------------------------------------- bad input


def _error(root: Path, **kw) -> InputError:
    with pytest.raises(InputError) as e:
        read_lyft_sequence(root, **kw)
    return e.value


def test_interrupted_write_reads_as_incomplete(tmp_path):
    out = write_drive(tmp_path / "half", close=False, n=5)
    assert len(list((out / "images").glob("*.jpeg"))) == 5
    e = _error(out)
    assert e.source == str(out.absolute() / "data") and "incomplete" in e.problem


def test_missing_tables_are_listed(drive_copy):
    (drive_copy / "data" / "sample.json").unlink()
    (drive_copy / "data" / "ego_pose.json").unlink()
    e = _error(drive_copy)
    assert "incomplete" in e.problem and "sample.json" in e.problem and "ego_pose.json" in e.problem


def test_missing_root_and_other_json_path(drive_copy, tmp_path):
    assert "not found" in _error(tmp_path / "nowhere").problem
    (drive_copy / "data").rename(drive_copy / "train_data")
    assert len(read_lyft_sequence(drive_copy, drive_copy / "train_data")) == N_FRAMES
    assert "not found" in _error(drive_copy).problem


def test_malformed_json_names_the_table(drive_copy):
    path = drive_copy / "data" / "ego_pose.json"
    path.write_text(path.read_text()[:-40])
    e = _error(drive_copy)
    assert e.source == str(path) and "malformed JSON" in e.problem
    path.write_text('{"token": "x"}')
    assert _error(drive_copy).source == str(path)


def test_duplicate_timestamps(drive_copy):
    sds = _table(drive_copy, "sample_data")
    sds[3]["timestamp"] = sds[4]["timestamp"]
    _dump(drive_copy, "sample_data", sds)
    e = _error(drive_copy)
    assert e.source.endswith("sample_data.json") and "share timestamp" in e.problem


def test_missing_images_are_reported(drive_copy):
    sds = sorted(_table(drive_copy, "sample_data"), key=lambda r: r["timestamp"])
    for sd in sds[:7]:
        (drive_copy / sd["filename"]).unlink()
    e = _error(drive_copy)
    assert "7 of 60" in e.problem and sds[0]["filename"] in e.problem and "..." in e.problem


def test_unknown_channel_and_scene(drive_copy):
    e = _error(drive_copy, channel="CAM_BACK")
    assert e.source.endswith("sensor.json") and "CAM_BACK" in e.problem and "CAM_FRONT" in e.problem
    e = _error(drive_copy, scenes=["sim-log-scene-0000", "nope"])
    assert e.source.endswith("scene.json") and "'nope'" in e.problem and "sim-log-scene-0000" in e.problem


def test_two_calibrations_name_the_scenes(drive_copy):
    calibs = _table(drive_copy, "calibrated_sensor")
    calibs.append({**calibs[0], "token": "recal", "translation": [1.7, 0.1, 1.45]})
    _dump(drive_copy, "calibrated_sensor", calibs)
    sds = _table(drive_copy, "sample_data")
    scene1 = {s["token"] for s in _table(drive_copy, "sample")
              if s["scene_token"] == _table(drive_copy, "scene")[1]["token"]}
    for sd in sds:
        if sd["sample_token"] in scene1:
            sd["calibrated_sensor_token"] = "recal"
    _dump(drive_copy, "sample_data", sds)
    e = _error(drive_copy)
    assert e.source.endswith("calibrated_sensor.json")
    assert "2 different calibrations" in e.problem and "sim-log-scene-0001" in e.problem
    assert len(read_lyft_sequence(drive_copy, scenes=["sim-log-scene-0001"])) == 10
    # the same values under another token count as one calibration
    calibs[-1]["translation"] = calibs[0]["translation"]
    _dump(drive_copy, "calibrated_sensor", calibs)
    assert len(read_lyft_sequence(drive_copy)) == N_FRAMES


def test_broken_reference_names_the_table(drive_copy):
    sds = _table(drive_copy, "sample_data")
    sds[0]["ego_pose_token"] = "gone"
    _dump(drive_copy, "sample_data", sds)
    e = _error(drive_copy)
    assert e.source.endswith("sample_data.json") and "ego_pose" in e.problem


def test_bad_odometry_file_is_an_input_error(drive_copy):
    path = drive_copy / "odometry.txt"
    path.write_text(path.read_text() + "1 2 3\n")
    e = _error(drive_copy)
    assert e.source == str(path) and "columns" in e.problem
    assert read_odometry  # imported for the public API


def test_writer_refuses_to_overwrite_silently(drive_copy):
    with pytest.raises(FileExistsError):
        LyftWriter(drive_copy, _camera(), map_origin=ORIGIN)
    w = LyftWriter(drive_copy, _camera(), map_origin=ORIGIN, overwrite=True)
    assert not (drive_copy / "data" / "scene.json").exists()
    assert not (drive_copy / "odometry.txt").exists()
    with pytest.raises(InputError, match="incomplete"):
        read_lyft_sequence(drive_copy)
    with pytest.raises(ValueError):
        w.add_frame(0.0, np.eye(4), b"not a jpeg")
    with pytest.raises(ValueError, match="no frames"):
        w.close()


def test_writer_checks_frames(tmp_path):
    w = LyftWriter(tmp_path / "d", _camera(), map_origin=ORIGIN)
    w.add_frame(1.0, np.eye(4), _jpeg(0))
    with pytest.raises(ValueError, match="increase"):
        w.add_frame(1.0, np.eye(4), _jpeg(1))
    ok, big = cv2.imencode(".jpg", np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(ValueError, match="10x10"):
        w.add_frame(2.0, np.eye(4), big.tobytes())
    with pytest.raises(ValueError, match="not the time of a frame"):
        w.close(Odometry(t_from=np.array([1.0]), t_to=np.array([1.3]), deltas=np.eye(4)[None]))


def test_interrupted_while_writing_tables_reads_as_incomplete(tmp_path, monkeypatch):
    import sparseloc.sim.lyft_writer as lw

    real = lw._write_json
    for stop in range(1, len(TABLE_NAMES)):
        calls = []

        def failing(path, table):
            if len(calls) == stop:
                raise KeyboardInterrupt
            calls.append(path)
            real(path, table)

        monkeypatch.setattr(lw, "_write_json", failing)
        with pytest.raises(KeyboardInterrupt):
            write_drive(tmp_path / f"cut{stop}", n=3)
        e = _error(tmp_path / f"cut{stop}")
        assert "incomplete" in e.problem, (stop, e)
