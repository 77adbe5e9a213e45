"""`sparseloc simulate ...` end to end on small drives and perception sets."""

import hashlib
import json

import numpy as np
import pytest
from click.testing import CliRunner

from sparseloc.cli import main
from sparseloc.datasets import Bdd100kSet, read_lyft_sequence
from sparseloc.maps import read_lanelet2, write_lanelet2
from sparseloc.sim.city import CityConfig, generate_city


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def digest(root):
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(root).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "drive"
    r = run("simulate", "drive", "--out", out, "--seed", 3, "--length-km", 0.12, "--fps", 5)
    assert r.exit_code == 0, r.output
    return out


def test_drive_layout_and_sdk(drive):
    from lyft_dataset_sdk.lyftdataset import LyftDataset

    for name in ("map.osm", "odometry.txt", "sparseloc_sim.json", "data/scene.json", "groundtruth/lights.json"):
        assert (drive / name).is_file(), name
    seq = read_lyft_sequence(drive)
    lyft = LyftDataset(data_path=drive, json_path=drive / "data", verbose=False)
    assert len(lyft.sample_data) == len(seq)
    sd = sorted(lyft.sample_data, key=lambda r: r["timestamp"])
    for k in (0, len(sd) // 2, len(sd) - 1):
        ego = lyft.get("ego_pose", sd[k]["ego_pose_token"])
        np.testing.assert_allclose(ego["translation"], seq.T_world_vehicle[k, :3, 3], atol=1e-9)
    cs = lyft.get("calibrated_sensor", sd[0]["calibrated_sensor_token"])
    np.testing.assert_allclose(cs["camera_intrinsic"], seq.camera.K, atol=1e-9)
    m = json.loads((drive / "sparseloc_sim.json").read_text())
    assert m["frames"] == len(seq) and abs(m["length_km"] - 0.12) < 0.01
    assert len(list((drive / "groundtruth" / "drivable").glob("*.png"))) == len(seq)
    hd = read_lanelet2(seq.map_path, seq.map_origin)
    assert hd.road_lanelets and hd.traffic_lights


def test_same_seed_same_bytes(drive, tmp_path):
    again = tmp_path / "again"
    assert run("simulate", "drive", "--out", again, "--seed", 3, "--length-km", 0.12).exit_code == 0
    assert digest(again) == digest(drive)


@pytest.mark.parametrize("args, expected", [
    (["--length-km", "-1"], "--length-km must be positive"),
    (["--fps", "0"], "--fps must be in (0, 30]"),
    (["--fps", "60"], "--fps must be in (0, 30]"),
    (["--map", "/nonexistent/map.osm"], "map file not found"),
])
def test_bad_arguments(tmp_path, args, expected):
    r = run("simulate", "drive", "--out", tmp_path / "x", *args)
    assert r.exit_code == 2 and expected in r.output and "Traceback" not in r.output
    assert not (tmp_path / "x").exists()


def test_output_folder_that_holds_something_else(tmp_path, drive):
    other = tmp_path / "other"
    other.mkdir()
    (other / "thesis.tex").write_text("precious")
    r = run("simulate", "drive", "--out", other, "--length-km", 0.05)
    assert r.exit_code == 2 and "holds something else" in r.output
    assert (other / "thesis.tex").read_text() == "precious"
    r = run("simulate", "drive", "--out", drive, "--length-km", 0.05)
    assert r.exit_code == 2 and "--overwrite" in r.output


def test_interrupted_run_leaves_no_dataset(tmp_path, monkeypatch):
    from sparseloc.sim import render

    calls = {"n": 0}
    orig = render.Renderer.render

    def flaky(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return orig(self, *a, **k)

    monkeypatch.setattr(render.Renderer, "render", flaky)
    out = tmp_path / "half"
    r = run("simulate", "drive", "--out", out, "--length-km", 0.1)
    assert r.exit_code != 0
    assert not out.exists()
    assert not any(p.name.startswith(".half") for p in tmp_path.iterdir())


def test_drive_on_a_real_lanelet2_map(tmp_path):
    city = generate_city(21, CityConfig(blocks_x=3, blocks_y=3))
    osm = write_lanelet2(city.map, tmp_path / "real.osm")
    out = tmp_path / "dressed"
    r = run("simulate", "drive", "--out", out, "--map", osm, "--length-km", 0.08)
    assert r.exit_code == 0, r.output
    seq = read_lyft_sequence(out)
    back = read_lanelet2(seq.map_path, seq.map_origin)
    assert len(back.road_lanelets) == len(city.map.road_lanelets)
    # the route stays on the map's roads: every pose lies near a lane centre
    pts = np.concatenate([ls.points[:, :2] for ls in back.lane_borders])
    d = np.min(np.linalg.norm(seq.T_world_vehicle[:, None, :2, 3] - pts[None, ::5], axis=2), axis=1)
    assert d.max() < 12.0


def test_perception_set_and_preview(tmp_path, drive):
    out = tmp_path / "bdd"
    r = run("simulate", "perception", "--out", out, "--images", 10, "--seed", 2, "--images-per-city", 4)
    assert r.exit_code == 0, r.output
    train, val = Bdd100kSet(out, "train"), Bdd100kSet(out, "val")
    assert len(train) + len(val) == 10 and len(val) >= 1
    city = lambda name: name.split("-")[1]  # noqa: E731
    assert not {city(s.name) for s in train} & {city(s.name) for s in val}
    # ceil(10 / 4) = 3 cities, each image from the one its name says
    assert json.loads((out / "sparseloc_sim.json").read_text())["cities"] == 3
    assert len({city(s.name) for s in train} | {city(s.name) for s in val}) == 3
    for ds in (train, val):
        lab = ds.load_drivable(0)
        assert set(np.unique(lab)) <= {0, 1, 2} and lab.shape == ds.load_image(0).shape[:2]
    for src, name in ((drive, "drive.png"), (out, "bdd.png")):
        r = run("simulate", "preview", src, "--out", tmp_path / name)
        assert r.exit_code == 0, r.output
        assert (tmp_path / name).stat().st_size > 10_000


def test_perception_set_is_deterministic(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        assert run("simulate", "perception", "--out", out, "--images", 4, "--seed", 5).exit_code == 0
    assert digest(a) == digest(b)
    r = run("simulate", "perception", "--out", tmp_path / "c", "--images", 1)
    assert r.exit_code == 2 and "at least 2" in r.output


def test_bdd_attributes_follow_the_rendered_look():
    from sparseloc.sim.pipeline import bdd_attributes
    from sparseloc.sim.render import Appearance

    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(40):
        look = Appearance.random(rng)
        a = bdd_attributes(look)
        seen.add((look.name, a["weather"], a["timeofday"]))
    assert seen == {("day", "clear", "daytime"), ("dusk", "clear", "dawn/dusk"),
                    ("overcast", "overcast", "daytime")}


def test_negative_light_weight_is_refused(tmp_path):
    r = run("simulate", "perception", "--out", tmp_path / "p", "--images", 2, "--light-weight", -1)
    assert r.exit_code == 2 and "--light-weight" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "p").exists()
