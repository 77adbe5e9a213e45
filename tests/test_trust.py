"""Trust: the map's frame, the overlap check, a pose graph that never stops, threads, bad maps
and output folders, one wrong light, and interrupted runs."""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ET

import gtsam
import numpy as np
import pytest
from click.testing import CliRunner

from sparseloc.backend.localizer import Localizer, LocalizerConfig, light_innovation
from sparseloc.cli import main
from sparseloc.errors import MapError
from sparseloc.maps import GeoOrigin, choose_map_frame, read_lanelet2, read_map, write_lanelet2
from sparseloc.outdir import INCOMPLETE_MARKER
from sparseloc.threads import default_threads, set_threads

from conftest import ORIGIN, build_fixture_map


# ------------------------------------------------------------------ the map's frame

def test_the_frame_rule_prefers_the_user_then_the_sequence_then_the_map():
    a, b, c = GeoOrigin(1, 2), GeoOrigin(3, 4), GeoOrigin(5, 6)
    assert choose_map_frame(a, b, c).source == "--origin" and choose_map_frame(a, b, c).origin == a
    assert choose_map_frame(None, b, c).origin == b
    assert choose_map_frame(None, None, c).source == "map"
    assert choose_map_frame().source == "extent" and choose_map_frame().origin is None


def test_a_geo_reference_in_the_file_is_the_maps_own_origin(tmp_path):
    hd = build_fixture_map()
    path = write_lanelet2(hd, tmp_path / "m.osm")
    root = ET.parse(path).getroot()
    geo = ET.Element("geoReference")
    geo.text = f"+proj=tmerc +lat_0={ORIGIN.lat} +lon_0={ORIGIN.lon} +k=1 +x_0=0 +y_0=0 +ellps=WGS84"
    root.insert(0, geo)
    ET.ElementTree(root).write(path)
    back, frame = read_map(path)
    assert frame.source == "map"
    assert (frame.origin.lat, frame.origin.lon) == (ORIGIN.lat, ORIGIN.lon)
    # about that origin (at height 0), the map's points are where they were written, 112 m lower
    np.testing.assert_allclose(back.lines[11].points[:, :2], hd.lines[11].points[:, :2], atol=1e-3)
    np.testing.assert_allclose(back.lines[11].points[:, 2], hd.lines[11].points[:, 2] + ORIGIN.alt, atol=1e-3)
    # a given origin still wins
    assert read_map(path, GeoOrigin(48.0, 8.0))[1].source == "--origin"


def test_origin_option_takes_two_or_three_numbers(tmp_path):
    path = write_lanelet2(build_fixture_map(), tmp_path / "m.osm")
    r2 = CliRunner().invoke(main, ["map-info", str(path), "--origin", str(ORIGIN.lat), str(ORIGIN.lon), "--json"])
    r3 = CliRunner().invoke(main, ["map-info", str(path), "--origin", str(ORIGIN.lat), str(ORIGIN.lon),
                                   str(ORIGIN.alt), "--json"])
    assert r2.exit_code == 0 and r3.exit_code == 0, r2.output + r3.output
    s2, s3 = json.loads(r2.stdout), json.loads(r3.stdout)
    assert s3["origin"]["alt"] == ORIGIN.alt and s2["origin"]["alt"] == 0.0
    assert s2["extent_m"]["min"][2] == pytest.approx(s3["extent_m"]["min"][2] + ORIGIN.alt, abs=1e-3)
    assert "extent" not in r2.stderr        # nothing to say: the user chose
    bad = CliRunner().invoke(main, ["map-info", str(path), "--origin", "95", "8"])
    assert bad.exit_code == 2 and "latitude" in bad.output and "Traceback" not in bad.output


# ------------------------------------------------------------------ bad maps and output folders

def _corrupt_node(src, dst, attr, value):
    root = ET.parse(src).getroot()
    node = next(root.iter("node"))
    if attr == "ele":
        for t in node.iter("tag"):
            if t.get("k") == "ele":
                t.set("v", value)
    else:
        node.set(attr, value)
    ET.ElementTree(root).write(dst)
    return node.get("id")


@pytest.mark.parametrize("attr, value", [("lat", "nan"), ("lon", "1e30"), ("lat", "inf"), ("ele", "1e30"),
                                         ("ele", "nan")])
def test_non_finite_or_absurd_coordinates_name_the_node(tmp_path, attr, value):
    src = write_lanelet2(build_fixture_map(), tmp_path / "m.osm")
    bad = tmp_path / "bad.osm"
    nid = _corrupt_node(src, bad, attr, value)
    with pytest.raises(MapError, match=f"node {nid}"):
        read_lanelet2(bad)
    r = CliRunner().invoke(main, ["map-info", str(bad)])
    lines = r.output.strip().splitlines()
    assert r.exit_code == 2 and len(lines) == 1 and str(bad) in lines[0] and f"node {nid}" in lines[0]


def test_a_map_far_from_its_origin_is_refused(tmp_path):
    src = write_lanelet2(build_fixture_map(), tmp_path / "m.osm")
    with pytest.raises(MapError, match="more than 1000 km"):
        read_lanelet2(src, GeoOrigin(ORIGIN.lat + 20.0, ORIGIN.lon))


@pytest.mark.parametrize("make", ["file", "parent_file"])
def test_a_bad_out_stops_before_any_work(tmp_path, make):
    f = tmp_path / "a_file"
    f.write_text("x")
    out = f if make == "file" else f / "sub" / "out"
    # the sequence does not exist either: --out is checked first, before anything is read
    r = CliRunner().invoke(main, ["localize", "--sequence", str(tmp_path / "nope"), "--oracle", "--out", str(out)])
    assert r.exit_code == 2 and "--out" in r.output and "Traceback" not in r.output
    assert str(f) in r.output.strip().splitlines()[-1]
    r = CliRunner().invoke(main, ["simulate", "drive", "--out", str(out), "--length-km", "0.1"])
    assert r.exit_code == 2 and "--out" in r.output and "Traceback" not in r.output


# ------------------------------------------------------------------ threads

def test_threads_follow_the_option_the_environment_and_the_affinity(monkeypatch, tmp_path):
    import torch

    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert default_threads() == 1
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert default_threads() == len(os.sched_getaffinity(0))
    before = torch.get_num_threads()
    try:
        path = write_lanelet2(build_fixture_map(), tmp_path / "m.osm")
        r = CliRunner().invoke(main, ["map-info", str(path), "--threads", "1"])
        assert r.exit_code == 0 and torch.get_num_threads() == 1
        assert set_threads(2) == 2 and torch.get_num_threads() == 2
        with pytest.raises(ValueError):
            set_threads(0)
        assert CliRunner().invoke(main, ["map-info", str(path), "--threads", "0"]).exit_code == 2
    finally:
        torch.set_num_threads(before)


# ------------------------------------------------------------------ a pose graph that never stops

def _straight_steps(n, step=1.0, yaw=0.0):
    d = gtsam.Pose3(gtsam.Rot3.Yaw(yaw), np.array([step, 0.0, 0.0])).matrix()
    return [d] * n


def test_500_frames_of_odometry_only_never_throw_and_the_uncertainty_grows(fixture_map):
    loc = Localizer(fixture_map, _camera(), LocalizerConfig())
    loc.initialize(0.0, np.eye(4))
    sig = np.array([1e-3, 1e-3, 2e-3, 0.02, 0.01, 0.005])
    horiz, lat = [], []
    for k, d in enumerate([None] + _straight_steps(499, 1.0, 0.002)):
        est = loc.step(0.2 * k, None, d, sig if d is not None else None)
        assert np.all(np.isfinite(est.pose)) and np.all(np.isfinite(est.covariance))
        horiz.append(np.sqrt(est.covariance[3, 3] + est.covariance[4, 4]))
        lat.append(np.sqrt(est.covariance[4, 4]))
    assert np.all(np.diff(lat) > 0) and np.all(np.diff(horiz) > 0)
    assert lat[-1] > 5 * lat[0]


class _FailingOnce:
    """A smoother that raises GTSAM's error once, at its ``at``-th update."""

    def __init__(self, inner, at):
        self.inner, self.at, self.n = inner, at, 0

    def update(self, *a):
        self.n += 1
        if self.n == self.at:
            raise RuntimeError("Indeterminant linear system detected while working near variable 7")
        return self.inner.update(*a)

    def __getattr__(self, name):
        return getattr(self.inner, name)


def test_a_singular_window_restarts_at_the_prediction_and_goes_on(fixture_map):
    sig = np.array([1e-3, 1e-3, 2e-3, 0.02, 0.01, 0.005])
    steps = [None] + _straight_steps(59, 1.0)
    runs = {}
    for fail in (False, True):
        loc = Localizer(fixture_map, _camera(), LocalizerConfig())
        loc.initialize(0.0, np.eye(4))
        if fail:
            loc._smoother = _FailingOnce(loc._smoother, at=30)
        out = [loc.step(0.2 * k, None, d, sig if d is not None else None) for k, d in enumerate(steps)]
        runs[fail] = (loc, out)
    loc, out = runs[True]
    assert loc.restarts == 1
    good = runs[False][1]
    for a, b in zip(out, good):
        np.testing.assert_allclose(a.pose[:3, 3], b.pose[:3, 3], atol=0.05)
    # the uncertainty is carried over (not reset to a small prior) and keeps growing
    s = np.array([np.sqrt(e.covariance[4, 4]) for e in out])
    assert s[29] >= 0.9 * s[28] and np.all(np.diff(s[29:]) > 0)


def _camera():
    from sparseloc.geometry import PinholeCamera, forward_camera_extrinsic

    return PinholeCamera.from_fov(640, 360, 70.0, forward_camera_extrinsic(1.6, 0.0, 1.5, np.radians(2.0)))


# ------------------------------------------------------------------ the light innovation gate

def test_light_innovation_matches_a_monte_carlo_of_the_pose():
    cam = _camera()
    T = gtsam.Pose3(gtsam.Rot3.Yaw(0.05), np.array([1.0, -0.5, 0.0]))
    P = np.diag([1e-5, 1e-5, 4e-4, 0.04, 0.09, 0.01])
    c = np.array([40.0, 2.0, 5.0])
    rng = np.random.default_rng(0)
    xi = rng.multivariate_normal(np.zeros(6), P, size=20000)
    uv = np.stack([cam.project(c[None], T.compose(gtsam.Pose3.Expmap(x)).matrix()).uv[0] for x in xi])
    S_mc = np.cov(uv.T)
    z = cam.project(c[None], T.matrix()).uv[0] + np.array([6.0, -2.0])
    d2 = light_innovation(cam, T, P, c, z, np.zeros(2), map_sigma=0.0, floor_px=0.0)
    nu = z - cam.project(c[None], T.matrix()).uv[0]
    assert d2 == pytest.approx(float(nu @ np.linalg.solve(S_mc, nu)), rel=0.05)
    assert light_innovation(cam, T, P, np.array([-40.0, 0.0, 5.0]), z, np.zeros(2)) == np.inf


# ------------------------------------------------------------------ interrupted runs

def test_a_killed_simulation_leaves_nothing_localize_accepts(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "drive"
    p = subprocess.Popen([sys.executable, "-m", "sparseloc", "simulate", "drive", "--out", str(out),
                          "--length-km", "0.3", "--threads", "1"], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    stage = tmp_path / ".drive.partial"
    deadline = time.time() + 120
    while time.time() < deadline and not (stage / "images").is_dir():
        time.sleep(0.2)
    time.sleep(1.0)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert not out.exists() and (stage / INCOMPLETE_MARKER).is_file()
    for folder in (out, stage):
        r = CliRunner().invoke(main, ["localize", "--sequence", str(folder), "--oracle", "--out",
                                      str(tmp_path / "o")])
        assert r.exit_code == 2 and "Traceback" not in r.output
    r = CliRunner().invoke(main, ["localize", "--sequence", str(stage), "--oracle", "--out", str(tmp_path / "o")])
    assert "interrupted write" in r.output
