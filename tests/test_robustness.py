"""The robustness table: recovery counting, the rows' commands, and a short end-to-end run."""

from __future__ import annotations

import json
import shlex

import numpy as np
import pytest

from sparseloc.errors import InputError
from sparseloc.experiments.robustness import (RobustnessConfig, drive_command, recovery_frames, robustness,
                                              robustness_markdown)
from sparseloc.sim.conditions import ROBUSTNESS_CONDITIONS


def test_recovery_counts_frames_from_the_onset_until_the_errors_hold_within_tolerance():
    lat = np.zeros(40)
    lon = np.zeros(40)
    assert recovery_frames(lat, lon, None) == -1           # no fault with an onset
    assert recovery_frames(lat, lon, 5) == 0               # never left the tolerance
    lat[12:20] = 0.6                                       # off from frame 12 to 19
    assert recovery_frames(lat, lon, 5, hold=10) == 15     # frames 20..29 hold: 20 - 5
    lon[24] = 2.0                                          # a relapse at 24: 25..34 hold
    assert recovery_frames(lat, lon, 5, hold=10) == 20
    lat[30:] = 0.4                                         # and off to the end
    assert recovery_frames(lat, lon, 5, hold=10) is None
    assert recovery_frames(np.zeros(40), np.zeros(40), 5, hold=10) == 0


def test_each_row_command_simulates_that_rows_conditions():
    from click.testing import CliRunner

    from sparseloc.cli import main

    for name, specs in ROBUSTNESS_CONDITIONS.items():
        args = shlex.split(drive_command(name, 31, 1.0))
        assert args[:3] == ["sparseloc", "simulate", "drive"]
        given = [args[i + 1] for i, a in enumerate(args) if a == "--condition"]
        assert tuple(given) == specs
        assert args[args.index("--seed") + 1] == "31" and args[args.index("--length-km") + 1] == "1"
    # the command's options are the simulator's own
    help_text = CliRunner().invoke(main, ["simulate", "drive", "--help"]).output
    for option in ("--out", "--seed", "--length-km", "--condition"):
        assert option in help_text


def test_unknown_rows_are_refused_with_the_choices():
    with pytest.raises(InputError, match="unknown condition row.*snow.*choose from clean"):
        RobustnessConfig(conditions=("clean", "snow"))


def test_markdown_marks_a_lost_lane_and_a_fault_not_recovered():
    r = {"mae_lat": 0.05, "mae_lon": 0.1, "mae_yaw_deg": 0.2, "max_lat": 0.3, "lane_kept": True,
         "recovery_frames": 4}
    lost = {**r, "max_lat": 3.4, "lane_kept": False, "recovery_frames": None}
    report = {"config": {"seed": 31, "length_km": 1.0}, "lane_kept_m": 1.0,
              "recovered": {"lat_m": 0.25, "lon_m": 0.75, "hold_frames": 10},
              "rows": [{"condition": "wheel-slip", "command": drive_command("wheel-slip", 31, 1.0),
                        "oracle": {"D+": r, "D": lost}}]}
    md = robustness_markdown(report, ("oracle",))
    row = next(line for line in md.splitlines() if line.startswith("| wheel-slip"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1:7] == ["0.050", "0.100", "0.200", "0.30", "kept", "4"]
    assert cells[7:13] == ["0.050", "0.100", "0.200", "3.40", "**lost**", "not by the end"]
    assert "--condition wheel-slip=0.3" in cells[13]


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("robust")
    cfg = RobustnessConfig(seed=5, length_km=0.2, conditions=("clean", "wheel-slip"), network=False)
    logs: list[str] = []
    return out, cfg, robustness(out, cfg, progress=False, log=logs.append), logs


def test_short_run_writes_the_table_and_finds_the_slip_onset(short_run):
    out, cfg, rep, _ = short_run
    assert json.loads((out / "robustness.json").read_text())["rows"] == rep["rows"]
    assert (out / "robustness.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "robustness.md").read_text()
    assert "| clean |" in md and "| wheel-slip |" in md
    clean, slip = rep["rows"]
    assert clean["oracle"]["D+"]["fault_onset_frame"] is None and clean["oracle"]["D+"]["recovery_frames"] == -1
    # the onset is the first frame at or after the burst's start, from the drive's own record
    manifest = json.loads((out / "drives" / "wheel-slip" / "sparseloc_sim.json").read_text())
    (fault,) = [f for f in manifest["condition_faults"] if f["kind"] == "wheel-slip"]
    from sparseloc.datasets import read_lyft_sequence

    ts = read_lyft_sequence(out / "drives" / "wheel-slip").timestamps
    assert slip["oracle"]["D+"]["fault_onset_frame"] == int(np.flatnonzero(ts >= fault["t_start"])[0])
    from sparseloc.evaluation import read_tum
    from sparseloc.experiments.robustness import run_dir
    from sparseloc.geometry import pose_error

    for row in rep["rows"]:
        for be in ("D+", "D"):
            r = row["oracle"][be]
            assert r["lane_kept"] == (r["max_lat"] < 1.0) and r["mae_lat"] <= r["max_lat"]
            # recomputed from the trajectory files the run wrote
            d = run_dir(out, row["condition"], "oracle", be)
            _, est = read_tum(d / "trajectory.tum")
            _, gt = read_tum(d / "groundtruth.tum")
            err = pose_error(gt, est)
            assert np.max(np.abs(err.lat)) == pytest.approx(r["max_lat"], abs=1e-5)
            assert np.mean(np.abs(err.lon)) == pytest.approx(r["mae_lon"], abs=1e-5)


def test_a_rerun_reuses_every_drive_and_run(short_run):
    out, cfg, rep, _ = short_run
    logs: list[str] = []
    again = robustness(out, cfg, progress=False, log=logs.append)
    assert again["rows"] == rep["rows"]
    assert not any("simulating" in line or "localizing" in line for line in logs), logs
