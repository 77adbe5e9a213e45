"""One drive, three map formats: simulated with `--map-format lyft` and over an Argoverse 2 map,
localized with the oracle from each file."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from sparseloc.cli import main

AV2_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "av2"


def run(*args):
    r = CliRunner().invoke(main, [str(a) for a in args])
    assert r.exit_code == 0, r.output
    return r


def localize(seq, map_path, out):
    run("localize", "--sequence", seq, "--map", map_path, "--oracle", "--out", out, "--threads", 1)
    return np.loadtxt(out / "trajectory.tum"), json.loads((out / "metrics.json").read_text())


@pytest.mark.skipif(importlib.util.find_spec("l5kit") is None, reason="l5kit is not installed (make install)")
def test_lanelet2_and_lyft_maps_give_the_same_trajectory(tmp_path):
    drive = tmp_path / "drive"
    run("simulate", "drive", "--out", drive, "--seed", 5, "--length-km", 0.1, "--map-format", "lyft", "--threads", 1)
    assert (drive / "semantic_map.pb").is_file() and (drive / "meta.json").is_file()
    assert json.loads((drive / "sparseloc_sim.json").read_text())["lyft_map"] == "semantic_map.pb"
    a, ma = localize(drive, drive / "map.osm", tmp_path / "osm")
    b, mb = localize(drive, drive / "semantic_map.pb", tmp_path / "pb")
    assert a.shape == b.shape and len(a) > 30
    np.testing.assert_allclose(a[:, 0], b[:, 0])
    assert np.abs(a[:, 1:4] - b[:, 1:4]).max() < 1e-3          # the same trajectory to 1 mm
    assert ma["mae"]["lat"] <= 0.10 and mb["mae"]["lat"] <= 0.10


@pytest.mark.skipif(not AV2_DIR.is_dir(), reason="the Argoverse 2 sample is not in ../shared/data/av2")
def test_drive_over_an_argoverse2_map(tmp_path):
    av2 = next(AV2_DIR.glob("log_map_archive_*.json"))
    drive = tmp_path / "drive"
    run("simulate", "drive", "--out", drive, "--seed", 0, "--length-km", 0.1, "--map", av2, "--threads", 1)
    a, ma = localize(drive, av2, tmp_path / "json")
    b, mb = localize(drive, drive / "map.osm", tmp_path / "osm")
    assert np.abs(a[:, 1:4] - b[:, 1:4]).max() < 1e-3
    assert ma["mae"]["lat"] <= 0.10
