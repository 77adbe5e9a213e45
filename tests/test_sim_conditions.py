"""Harder worlds (sparseloc.sim.conditions): each condition changes its own stage and nothing
else, and a drive without conditions is what the simulator wrote before them (its data byte for
byte, its images to a tolerance that the image codec's versions keep)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from sparseloc.cli import main
from sparseloc.datasets import OdometryModel, read_lyft_sequence, read_odometry
from sparseloc.datasets.sequence import Odometry
from sparseloc.errors import InputError
from sparseloc.geometry import rot_to_ypr
from sparseloc.maps import read_lanelet2
from sparseloc.sim.city import CityConfig, generate_city
from sparseloc.sim.conditions import (
    CONDITION_NAMES,
    CONDITIONS,
    ROBUSTNESS_CONDITIONS,
    WorldConditions,
    condition_look,
    condition_map,
    condition_odometry,
    condition_odometry_model,
    condition_world,
    line_normals,
    parse_conditions,
    renderer_sun,
    traffic_options,
)
from sparseloc.sim.drive import DriveConfig, simulate_drive
from sparseloc.sim.lanegraph import LaneGraph
from sparseloc.sim.pipeline import CameraConfig, simulate_drive_dataset
from sparseloc.sim.render import Appearance, Renderer
from sparseloc.sim.signals import SignalPlan
from sparseloc.sim.traffic import Traffic

SEED, LENGTH_KM, CITY = 3, 0.12, CityConfig(blocks_x=3, blocks_y=3)   # a drive past traffic lights
GOLDEN_SEED = 5
# The clean drive of before: simulate_drive_dataset(seed=5, length_km=0.12, city=3×3 blocks, no
# intersection edges) as the simulator wrote it before the conditions existed (commit 152acc6;
# the pins below were taken with OpenCV 5.1 from a simulator whose bytes under the OpenCV of then
# were 152acc6's). The files OpenCV encodes (camera JPEGs, PNG label rasters) are pinned by each
# image's mean per channel, to IMAGE_MEAN_TOL: OpenCV's releases rasterise and encode a few
# pixels differently (4.11-4.13, 4.14 and 5.x give three different sets of bytes for the same
# scene; the JPEGs' means differ by < 0.02 grey levels, the label rasters' by two pixels of
# 230 400), so their bytes would pin the library, not the simulator. The odometry's numbers come
# out of matrix products whose last bits depend on the BLAS kernel the CPU selects (3e-14 between
# OpenBLAS's Haswell and Prescott kernels, OPENBLAS_CORETYPE), so odometry.txt is pinned by its
# values, to ODOMETRY_TOL. Every other file (poses, map, metadata) is pinned byte for byte by
# CLEAN_DRIVE_DIGEST. A deliberate change of the simulator's output changes them: regenerate all
# three with ``python tests/test_sim_conditions.py DIR`` and say so in the commit. (The digest was
# re-taken without odometry.txt when the old pin, which held its bytes, stopped holding on a CPU
# whose OpenBLAS kernel differed: the simulator's code had not changed since the pin was taken.)
CLEAN_DRIVE_DIGEST = "ede783dd8d54c1189675de1e5be52f2d3b0cd842e469a9aadd04328ade28002b"
CLEAN_DRIVE_IMAGES = Path(__file__).parent / "data" / "clean_drive_image_means.json"
CLEAN_DRIVE_ODOMETRY = Path(__file__).parent / "data" / "clean_drive_odometry.txt"
ODOMETRY_TOL = 1e-12
# by file type: grey levels of a camera JPEG; label raster: 5e-4 = about 100 pixels a class over
IMAGE_MEAN_TOL = {".jpeg": 0.1, ".png": 5e-4}
ENCODED = tuple(IMAGE_MEAN_TOL)
BY_VALUE = (*ENCODED, "odometry.txt")     # pinned by their values, not their bytes


def folder_digest(root: Path, skip: tuple[str, ...] = ()) -> str:
    """sha256 over every file's relative path and content digest, in path order; files ending in
    ``skip`` add their path only."""
    h = hashlib.sha256()
    for p in sorted(q for q in Path(root).rglob("*") if q.is_file()):
        h.update(p.relative_to(root).as_posix().encode())
        if not p.name.endswith(skip):
            h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def image_means(root: Path) -> dict[str, list[float]]:
    """Each encoded image's mean per channel (decoded as stored), by relative path."""
    out = {}
    for p in sorted(q for q in Path(root).rglob("*") if q.is_file() and q.name.endswith(ENCODED)):
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED).astype(float)
        means = img.reshape(img.shape[0] * img.shape[1], -1).mean(0)     # (channels,)
        out[p.relative_to(root).as_posix()] = [round(float(m), 6) for m in means]
    return out


def files(root: Path, pattern: str) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(Path(root).glob(pattern))}


def drive_dataset(tmp_path_factory, name: str, specs: tuple[str, ...], seed: int = SEED) -> Path:
    out = tmp_path_factory.mktemp(name) / "drive"
    simulate_drive_dataset(out, seed=seed, length_km=LENGTH_KM, city=CITY, progress=False,
                           conditions=parse_conditions(specs))
    return out


@pytest.fixture(scope="module")
def golden(tmp_path_factory):
    return golden_drive(tmp_path_factory.mktemp("golden") / "drive")


def golden_drive(out: Path) -> Path:
    """The clean drive the pins above describe, written to ``out``."""
    simulate_drive_dataset(out, seed=GOLDEN_SEED, length_km=LENGTH_KM, progress=False,
                           city=CityConfig(blocks_x=3, blocks_y=3, road_edges=False))
    return out


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    return drive_dataset(tmp_path_factory, "clean", ())


@pytest.fixture(scope="module")
def faults(tmp_path_factory):
    return drive_dataset(tmp_path_factory, "faults", ("moved-light=4", "weak-imu"))


@pytest.fixture(scope="module")
def night(tmp_path_factory):
    return drive_dataset(tmp_path_factory, "night", ("night",))


@pytest.fixture(scope="module")
def scene():
    """The world, drive and camera of the clean drive (no files)."""
    world = generate_city(SEED, CITY)
    graph = LaneGraph(world.map)
    signals = SignalPlan(world.map, seed=world.seed)
    drive = simulate_drive(world, seed=SEED + 1, config=DriveConfig(length_m=LENGTH_KM * 1000.0, fps=5.0),
                           graph=graph, signals=signals)
    return world, graph, signals, drive, CameraConfig().camera()


# -- parsing -------------------------------------------------------------------------------


def test_every_condition_parses_bare_and_with_its_value():
    c = parse_conditions(["night", "rain", "traffic=heavy", "worn-paint=0.3", "moved-light=4",
                          "missing-light=2", "missing-border", "shifted-border=0.5", "weak-imu", "wheel-slip"])
    assert (c.night, c.rain, c.traffic, c.worn_paint, c.moved_light) == (True, True, "heavy", 0.3, 4.0)
    assert (c.missing_light, c.missing_border, c.shifted_border, c.weak_imu, c.wheel_slip) == (2, 1, 0.5, True, 0.3)
    assert parse_conditions(["low-sun"]).low_sun and parse_conditions(["traffic"]).traffic == "heavy"
    assert parse_conditions([]) == WorldConditions() and WorldConditions().clean
    assert WorldConditions.from_dict(c.to_dict()) == c
    assert json.loads(json.dumps(c.to_dict()))["worn-paint"] == 0.3
    assert set(CONDITION_NAMES) == {s.name for s in CONDITIONS}
    for specs in ROBUSTNESS_CONDITIONS.values():   # the named rows a robustness table loops over
        parse_conditions(specs)
    assert ROBUSTNESS_CONDITIONS["clean"] == ()


@pytest.mark.parametrize("specs, words", [
    (["fog"], "unknown condition 'fog'; choose from night, rain"),
    (["worn-paint=1.5"], "worn-paint=1.5: expected a number in (0, 1]"),
    (["worn-paint=0"], "expected a number in (0, 1]"),
    (["moved-light=abc"], "moved-light=abc: expected a number in (0, 10]"),
    (["missing-light=0"], "expected an integer in 1..20"),
    (["traffic=light"], "expected normal or heavy"),
    (["night=1"], "night takes no value"),
    (["night", "night"], "night is given twice"),
    (["night", "low-sun"], "night and --condition low-sun do not go together"),
])
def test_bad_conditions_are_one_line_naming_the_option_and_the_choices(specs, words):
    with pytest.raises(InputError, match="--condition") as e:
        parse_conditions(specs)
    assert words in str(e.value) and "\n" not in str(e.value)


def test_the_cli_refuses_a_bad_condition_in_one_line_and_explains_each_in_its_help(tmp_path):
    r = CliRunner().invoke(main, ["simulate", "drive", "--out", str(tmp_path / "x"), "--condition", "fog"])
    assert r.exit_code == 2 and "Traceback" not in r.output
    lines = [x for x in r.output.splitlines() if x.strip()]
    assert lines == ["error: --condition: unknown condition 'fog'; choose from " + ", ".join(CONDITION_NAMES)]
    r = CliRunner().invoke(main, ["simulate", "drive", "--out", str(tmp_path / "x"), "--condition", "wheel-slip=9"])
    assert r.exit_code == 2 and "wheel-slip=9: expected a number in (0, 2]" in r.output
    assert not (tmp_path / "x").exists()
    help_text = CliRunner().invoke(main, ["simulate", "drive", "--help"]).output
    for name in CONDITION_NAMES:
        assert f"\n    {name}" in help_text, name


# -- no condition: the drive of before --------------------------------------------------------


def test_a_drive_without_conditions_is_the_drive_of_before(golden, clean):
    assert folder_digest(golden, skip=BY_VALUE) == CLEAN_DRIVE_DIGEST
    odo_want, odo_got = (np.loadtxt(f, comments="#") for f in (CLEAN_DRIVE_ODOMETRY, golden / "odometry.txt"))
    assert odo_got.shape == odo_want.shape
    np.testing.assert_allclose(odo_got, odo_want, rtol=0, atol=ODOMETRY_TOL)
    want, got = json.loads(CLEAN_DRIVE_IMAGES.read_text()), image_means(golden)
    assert sorted(got) == sorted(want)
    off = {k: np.abs(np.subtract(got[k], want[k])).max() / IMAGE_MEAN_TOL[Path(k).suffix] for k in want}
    assert max(off.values()) < 1, sorted(off.items(), key=lambda kv: -kv[1])[:3]   # in units of the tolerance
    for d in (golden, clean):
        assert "conditions" not in json.loads((d / "sparseloc_sim.json").read_text())
        assert not (d / "groundtruth" / "map.osm").exists()


def test_the_intersections_edges_change_the_map_and_nothing_else(golden, tmp_path_factory):
    """The default city (with the drivable area's edges as road_border lines) writes the same
    images, labels, poses and odometry as the golden drive; its map.osm is the golden map plus
    road_border lines."""
    edged = drive_dataset(tmp_path_factory, "edged", (), seed=GOLDEN_SEED)
    every = lambda root: {k: v for k, v in files(root, "**/*.*").items() if (root / k).is_file()}  # noqa: E731
    a, b = every(golden), every(edged)
    assert a.keys() == b.keys() and len(a) > 10
    assert [k for k in a if a[k] != b[k]] == ["map.osm"]
    before = read_lanelet2(golden / "map.osm", read_lyft_sequence(golden).map_origin)
    after = read_lanelet2(edged / "map.osm", read_lyft_sequence(edged).map_origin)
    added = set(after.lines) - set(before.lines)
    assert added and {after.lines[i].type for i in added} == {"road_border"}
    for i, ls in before.lines.items():
        np.testing.assert_array_equal(after.lines[i].points, ls.points)


def test_the_default_odometry_model_writes_what_it_wrote():
    d = OdometryModel().to_dict()
    assert "pitch_rate_bias" not in d and OdometryModel(**{**d, "alpha": tuple(d["alpha"])}) == OdometryModel()
    assert condition_odometry_model(OdometryModel(), WorldConditions()) is not None
    assert np.array_equal(OdometryModel().step_sigma(8.0, 0.1, 0.2),
                          OdometryModel(pitch_rate_bias=0.0).step_sigma(8.0, 0.1, 0.2))


# -- map and odometry faults: only map.osm / odometry.txt -------------------------------------


def test_map_and_odometry_faults_change_only_the_map_and_the_odometry(clean, faults):
    assert files(clean, "images/*") == files(faults, "images/*")
    assert files(clean, "groundtruth/drivable/*") == files(faults, "groundtruth/drivable/*")
    assert files(clean, "groundtruth/lights.json") == files(faults, "groundtruth/lights.json")
    assert files(clean, "data/*") == files(faults, "data/*")
    # the true map goes beside the outdated one
    assert (faults / "groundtruth" / "map.osm").read_bytes() == (clean / "map.osm").read_bytes()
    m = json.loads((faults / "sparseloc_sim.json").read_text())
    assert m["conditions"] == {"moved-light": 4.0, "weak-imu": True}
    assert [f["kind"] for f in m["condition_faults"]] == ["moved-light"]
    assert m["odometry_model"]["pitch_rate_bias"] > 0


def test_moved_light_moves_exactly_one_light_by_its_distance(clean, faults):
    a = read_lanelet2(clean / "map.osm")
    b = read_lanelet2(faults / "map.osm")
    assert set(a.traffic_lights) == set(b.traffic_lights)
    moved = {i: float(np.linalg.norm(b.traffic_lights[i].center - a.traffic_lights[i].center))
             for i in a.traffic_lights}
    changed = {i: d for i, d in moved.items() if d > 1e-3}
    assert len(changed) == 1 and abs(next(iter(changed.values())) - 4.0) < 0.02
    (lid,) = changed
    dz = b.traffic_lights[lid].center[2] - a.traffic_lights[lid].center[2]
    assert abs(dz) < 0.01                        # moved horizontally
    assert a.lines == b.lines and a.lanelets == b.lanelets and a.rules == b.rules


def test_weak_imu_leaves_x_y_yaw_and_worsens_z_pitch_roll(clean, faults):
    a = read_odometry(clean / "odometry.txt")
    b = read_odometry(faults / "odometry.txt")
    assert np.array_equal(a.t_from, b.t_from)
    np.testing.assert_allclose(b.deltas[:, :2, 3], a.deltas[:, :2, 3], atol=2e-6)   # x, y
    ya, yb = rot_to_ypr(a.deltas[:, :3, :3]), rot_to_ypr(b.deltas[:, :3, :3])
    np.testing.assert_allclose(yb[:, 0], ya[:, 0], atol=2e-6)                        # yaw
    # z, pitch, roll: the clean steps are the truth ± 5 mm / 0.05°, the weak ones ×10 (+ bias)
    for col in (1, 2):
        assert np.std(yb[:, col] - ya[:, col]) > 5 * np.radians(0.05)
    assert np.std(b.deltas[:, 2, 3] - a.deltas[:, 2, 3]) > 5 * 0.005
    bias = np.mean(yb[:, 1] - ya[:, 1]) / np.median(np.diff(a.t_from))
    assert abs(bias - np.radians(0.1)) < 3 * np.radians(0.5) / np.sqrt(len(yb)) / 0.2


def test_missing_and_shifted_borders_and_a_missing_light(scene):
    world, _, _, drive, cam = scene
    hd = world.map
    cond = parse_conditions(["missing-light", "missing-border", "shifted-border=0.5"])
    out, done = condition_map(hd, cond, drive, cam, SEED)
    kinds = {d["kind"]: d for d in done}
    (gone_light,) = kinds["missing-light"]["lights"]
    assert set(hd.traffic_lights) - set(out.traffic_lights) == {gone_light}
    assert all(gone_light not in r.lights for r in out.rules.values())
    (gone,) = kinds["missing-border"]["lines"]
    shifted = kinds["shifted-border"]["line"]
    changed = {i for i in hd.lines if hd.lines[i] != out.lines[i]}
    assert changed == {gone, shifted}
    assert hd.lines[gone].visible and not out.lines[gone].visible
    assert gone not in {ls.id for ls in out.lane_borders}
    d = out.lines[shifted].points - hd.lines[shifted].points
    np.testing.assert_allclose(np.linalg.norm(d[:, :2], axis=1), 0.5, atol=1e-6)
    n = line_normals(hd.lines[shifted].points)
    assert np.all(np.abs(np.einsum("ij,ij->i", d, n)) > 0.49)     # sideways, not along the line
    assert out.lanelets.keys() == hd.lanelets.keys()
    again, _ = condition_map(hd, cond, drive, cam, SEED)            # seeded
    assert again == out
    same, done = condition_map(hd, WorldConditions(), drive, cam, SEED)
    assert same is hd and done == []


def test_a_fault_the_drive_cannot_have_is_a_clear_error(scene):
    world, _, _, drive, cam = scene
    with pytest.raises(InputError, match="missing-light: the drive has .* traffic lights in view to choose from, needs 20"):
        condition_map(world.map, parse_conditions(["missing-light=20"]), drive, cam, SEED)


def test_wheel_slip_is_one_burst_of_longer_steps(scene):
    _, _, _, drive, _ = scene
    from sparseloc.datasets import emulate_odometry

    odo = emulate_odometry(drive.poses, drive.timestamps, OdometryModel(), seed=SEED + 2)
    out, (rec,) = condition_odometry(odo, drive, parse_conditions(["wheel-slip=0.3"]), SEED)
    ratio = np.linalg.norm(out.deltas[:, :3, 3], axis=1) / np.maximum(np.linalg.norm(odo.deltas[:, :3, 3], axis=1), 1e-9)
    burst = np.flatnonzero(np.abs(ratio - 1.3) < 1e-9)
    assert len(burst) == rec["steps"] == 10 and np.all(np.diff(burst) == 1)
    assert np.allclose(np.delete(ratio, burst), 1.0)
    assert np.array_equal(out.deltas[:, :3, :3], odo.deltas[:, :3, :3])
    same, done = condition_odometry(odo, drive, WorldConditions(), SEED)
    assert same is odo and done == []
    assert isinstance(out, Odometry)


# -- what the camera sees ----------------------------------------------------------------------


def test_night_is_dark_with_glowing_lamps_and_keeps_map_and_odometry(clean, night):
    assert files(clean, "map.osm") == files(night, "map.osm")
    assert files(clean, "odometry.txt") == files(night, "odometry.txt")
    assert files(clean, "groundtruth/drivable/*") == files(night, "groundtruth/drivable/*")
    day_images = read_lyft_sequence(clean).images
    images = read_lyft_sequence(night).images          # in frame order
    day = [cv2.imread(str(p)).mean() for p in day_images[::8]]
    dark = [cv2.imread(str(p)).mean() for p in images[::8]]
    assert np.mean(dark) < 0.55 * np.mean(day)
    # lit traffic lamps: brighter than the ring around their box
    lights = json.loads((night / "groundtruth" / "lights.json").read_text())
    contrasts = []
    for fr in lights:
        for lb in fr["lights"]:
            x1, y1, x2, y2 = lb["box"]
            if y2 - y1 < 8 or lb["occluded"] > 0.2 or lb["truncated"]:
                continue
            img = cv2.imread(str(images[fr["frame"]]), cv2.IMREAD_GRAYSCALE)
            inner = img[int(y1):int(np.ceil(y2)), int(x1):int(np.ceil(x2))]
            pad = int(y2 - y1)
            ring = img[max(int(y1) - pad, 0):int(y2) + pad, max(int(x1) - pad, 0):int(x2) + pad]
            contrasts.append(float(inner.max()) / max(float(np.median(ring)), 1.0))
    assert contrasts and np.median(contrasts) > 3.0


def test_headlights_light_the_road_ahead_only():
    from sparseloc.sim.render.effects import headlight_illuminance

    ahead = headlight_illuminance(np.array([[12.0, 0.0, 0.0], [30.0, 0.0, 0.0], [12.0, 0.0, 3.0]]), 1.0)
    behind = headlight_illuminance(np.array([[-8.0, 0.0, 0.0], [12.0, 25.0, 0.0]]), 1.0)
    assert ahead[0] > ahead[1] > 0.01 and ahead[2] == 0.0 and np.all(behind < 1e-3)


def test_appearance_conditions_change_the_frame_and_nothing_without_them(scene):
    world, graph, signals, drive, cam = scene
    k = len(drive) // 3
    look = Appearance.random(np.random.default_rng(SEED + 4))

    def frame(specs, seed_rng=True):
        cond = parse_conditions(specs)
        seen, _ = condition_world(world, cond, SEED)
        r = Renderer(seen, cam, seed=SEED, sun=renderer_sun(cond, drive))
        tr = Traffic(graph, drive, seed=SEED + 3, **traffic_options(cond))
        return r.render(drive.poses[k], direct_lanelets=drive.direct[k], movers=tr.boxes(k),
                        appearance=condition_look(look, cond, drive),
                        light_states=signals.light_states(drive.timestamps[k]),
                        rng=np.random.default_rng([SEED, k]))

    base = frame([])
    assert condition_look(look, WorldConditions(), drive) is look and not look.conditioned
    rain, low = frame(["rain"]), frame(["low-sun"])
    gray = lambda f: cv2.cvtColor(f.image, cv2.COLOR_RGB2GRAY).astype(float)
    assert gray(rain).std() < 0.8 * gray(base).std() and gray(rain).mean() < gray(base).mean()
    assert np.array_equal(rain.drivable, base.drivable)            # the labels keep the truth
    assert not np.array_equal(low.image, base.image) and np.array_equal(low.drivable, base.drivable)
    heavy = Traffic(graph, drive, seed=SEED + 3, heavy=True)
    normal = Traffic(graph, drive, seed=SEED + 3)
    assert len(heavy.cars) == 6 * len(normal.cars)
    assert sum(len(heavy.boxes(i)) for i in range(len(drive))) > 2 * sum(len(normal.boxes(i)) for i in range(len(drive)))


def test_worn_paint_removes_or_wears_that_share_of_the_painted_lines(scene):
    world = scene[0]
    out, (rec,) = condition_world(world, parse_conditions(["worn-paint=0.4"]), SEED)
    assert out.map is world.map                                     # the map keeps the lines
    chosen = rec["lines_gone"] + rec["lines_worn"]
    assert len(chosen) == round(0.4 * rec["painted_lines"]) and rec["lines_gone"]
    left = {m.line_id for m in out.markings}
    assert not left & set(rec["lines_gone"])
    assert all(m.wear == 1.0 for m in out.markings if m.line_id in rec["lines_worn"])
    untouched = [m for m in world.markings if m.line_id not in chosen]
    kept = [m for m in out.markings if m.line_id not in chosen]
    assert len(kept) == len(untouched) and all(a is b for a, b in zip(kept, untouched))


if __name__ == "__main__":   # regenerate the clean drive's pins: python tests/test_sim_conditions.py DIR
    import sys

    root = golden_drive(Path(sys.argv[1]))
    CLEAN_DRIVE_IMAGES.parent.mkdir(exist_ok=True)
    rows = [f"  {json.dumps(k)}: {json.dumps(v)}" for k, v in image_means(root).items()]
    CLEAN_DRIVE_IMAGES.write_text("{\n" + ",\n".join(rows) + "\n}\n")
    CLEAN_DRIVE_ODOMETRY.write_bytes((root / "odometry.txt").read_bytes())
    print("CLEAN_DRIVE_DIGEST =", folder_digest(root, skip=BY_VALUE))
