"""End to end: `reproduce` on a short drive; its numbers recomputed with outside tools."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sparseloc.experiments.reproduce import (TABLE2_ROWS, ReproduceConfig, StageCache, Stages, code_digest,
                                             read_trials_csv, reproduce)
from sparseloc.experiments.single_frame import paired_differences
from sparseloc.perception import DEFAULT_CHECKPOINT

needs_checkpoint = pytest.mark.skipif(not DEFAULT_CHECKPOINT.is_file(), reason="no shipped checkpoint")

CFG = ReproduceConfig(seed=5, length_km=0.12, heldout_images=6, trials=6, noise=((0.5, 2.5), (1.0, 7.5)))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro")
    logs: list[str] = []
    rep = reproduce(out, CFG, progress=False, log=logs.append)
    return out, rep, logs


@needs_checkpoint
def test_report_has_the_documented_keys(run):
    out, rep, _ = run
    on_disk = json.loads((out / "report.json").read_text())
    assert set(on_disk) >= {"table1", "table2", "calibration", "figures"}
    assert len(on_disk["table1"]) == 2 * len(CFG.noise)
    for row in on_disk["table1"]:
        assert set(row) >= {"noise_m", "noise_deg", "costmap", "success_rate", "lat", "z", "yaw", "pitch", "roll"}
        assert 0.0 <= row["success_rate"] <= 1.0
    assert set(on_disk["table2"]) == set(TABLE2_ROWS)
    for row in on_disk["table2"].values():
        assert set(row["rmse"]) == set(row["mae"]) == {"lon", "lat", "z", "yaw", "pitch", "roll"}
    assert set(on_disk["calibration"]) >= {"ece", "ence"}
    for name in on_disk["figures"]:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"]({name})" in (out / "report.md").read_text()


@needs_checkpoint
def test_ablation_goes_from_the_paper_to_the_default_one_addition_at_a_time(run):
    from sparseloc.backend import ADDITIONS

    out, rep, _ = run
    rows = json.loads((out / "ablation.json").read_text())
    assert rows == rep["ablation"] and "## Ablation" in (out / "report.md").read_text()
    for cm in ("D+", "D"):
        cum = [r for r in rows if r["costmap"] == cm and r["kind"] == "cumulative"]
        assert cum[0]["name"] == "paper" and cum[0]["additions"] == []
        for a, b in zip(cum, cum[1:]):
            new = set(b["additions"]) - set(a["additions"])
            assert set(a["additions"]) < set(b["additions"]) and len(new) == 1 and b["name"] == f"+ {new.pop()}"
        default = [r for r in cum if r["default"]]
        assert len(default) == 1 and default[0] is cum[-1]
        # the default row is Table II's run: the same numbers (for D from a run whose D+-only
        # combination differs, which D must ignore); equal to ~1e-9 relative, the
        # differences a drive's worth of floating-point reassociation leaves, far below what
        # any other configuration changes
        assert default[0]["mae"] == pytest.approx(rep["table2"][cm]["mae"], rel=1e-6, abs=1e-12), cm
    assert [r["additions"] for r in rows if r["costmap"] == "D+" and r["kind"] == "cumulative"][-1] == list(ADDITIONS)
    combine = {r["name"]: r for r in rows if r["kind"] == "combine"}
    assert combine["default, combine=dist"]["mae"] == rep["table2"]["D+"]["mae"]


@needs_checkpoint
def test_table2_recomputed_with_evo(run):
    """Every Table II number from the saved TUM files with evo's file reader and Lie algebra."""
    from evo.core import lie_algebra, metrics, sync, transformations
    from evo.tools import file_interface

    out, rep, _ = run
    for name in TABLE2_ROWS:
        d = out / "runs" / name
        ref = file_interface.read_tum_trajectory_file(str(d / "groundtruth.tum"))
        est = file_interface.read_tum_trajectory_file(str(d / "trajectory.tum"))
        ref, est = sync.associate_trajectories(ref, est)
        rel = [lie_algebra.relative_se3(a, b) for a, b in zip(ref.poses_se3, est.poses_se3)]
        comp = np.array([[E[0, 3], E[1, 3], E[2, 3],
                          *np.degrees(transformations.euler_from_matrix(E[:3, :3], "rzyx"))] for E in rel])
        comp[:, 3:] = (comp[:, 3:] + 180.0) % 360.0 - 180.0
        want = rep["table2"][name]
        for i, c in enumerate(("lon", "lat", "z", "yaw", "pitch", "roll")):
            assert want["rmse"][c] == pytest.approx(np.sqrt(np.mean(comp[:, i] ** 2)), rel=1e-5, abs=1e-6), (name, c)
            assert want["mae"][c] == pytest.approx(np.mean(np.abs(comp[:, i])), rel=1e-5, abs=1e-6), (name, c)
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((ref, est))
        ours = np.sqrt(sum(want["rmse"][c] ** 2 for c in ("lon", "lat", "z")))
        assert ape.get_statistic(metrics.StatisticsType.rmse) == pytest.approx(ours, rel=1e-5)


@needs_checkpoint
def test_table1_paired_differences_agree_with_the_rows(run):
    """report.json's D+ − D per noise level is the rows' rate difference, from the same trials."""
    out, rep, _ = run
    rate = {(r["noise_m"], r["costmap"]): r["success_rate"] for r in rep["table1"]}
    assert [(p["noise_m"], p["noise_deg"]) for p in rep["table1_paired"]] == [tuple(n) for n in CFG.noise]
    for p in rep["table1_paired"]:
        assert p["trials"] == CFG.trials
        assert p["diff"] == pytest.approx(rate[(p["noise_m"], "D+")] - rate[(p["noise_m"], "D")])
        assert p["dplus_only"] - p["d_only"] == round(p["diff"] * CFG.trials)
    assert "D+ − D, points" in (out / "report.md").read_text()


def test_paired_difference_is_mcnemars_and_scipys_standard_error():
    """The paired SE from the discordant counts (McNemar's variance) and from scipy's sem of the
    per-trial differences; the trial order does not matter; unpaired logs are refused."""
    from scipy import stats

    rng = np.random.default_rng(3)
    n = 150
    d_ok = rng.random(n) < 0.55
    dp_ok = np.where(rng.random(n) < 0.8, d_ok, rng.random(n) < 0.7)   # correlated outcomes
    log = [{"noise_m": 0.75, "noise_deg": 5.0, "costmap": c, "trial": i, "success": bool(ok[i])}
           for c, ok in (("D", d_ok), ("D+", dp_ok)) for i in range(n)]
    rng.shuffle(log)
    (p,) = paired_differences(log)
    b, c = int(np.sum(dp_ok & ~d_ok)), int(np.sum(d_ok & ~dp_ok))
    assert (p.dplus_only, p.d_only, p.trials) == (b, c, n)
    assert p.diff == pytest.approx((b - c) / n)
    assert p.se == pytest.approx(np.sqrt((b + c - (b - c) ** 2 / n) / (n * (n - 1))))
    assert p.se == pytest.approx(stats.sem(dp_ok.astype(float) - d_ok.astype(float)))
    assert p.se < p.se_unpaired
    with pytest.raises(ValueError, match="same trials"):
        paired_differences([t for t in log if not (t["costmap"] == "D" and t["trial"] == 7)])


@needs_checkpoint
def test_table1_recomputed_from_saved_trials(run):
    """Success rates and mean errors from the saved poses, with scipy's rotations."""
    from scipy.spatial.transform import Rotation

    out, rep, _ = run
    trials = read_trials_csv(out / "table1_trials.csv")
    assert len(trials) == 2 * len(CFG.noise) * CFG.trials
    for row in rep["table1"]:
        mine = [t for t in trials if t["noise_m"] == row["noise_m"] and t["costmap"] == row["costmap"]]
        assert len(mine) == CFG.trials
        ok, errs = [], []
        for t in mine:
            E = np.linalg.solve(t["T_gt"], t["T_final"])
            yaw, pitch, roll = Rotation.from_matrix(E[:3, :3]).as_euler("ZYX", degrees=True)
            good = t["points"] > 0 and abs(E[1, 3]) < 0.5 and abs(yaw) < 2.5
            ok.append(good)
            if good:
                errs.append([abs(E[1, 3]), abs(E[2, 3]), abs(yaw), abs(pitch), abs(roll)])
            # the start really is inside the row's noise box
            S = np.linalg.solve(t["T_gt"], t["T_start"])
            assert np.all(np.abs(S[:3, 3]) <= row["noise_m"] + 1e-9)
        assert row["success_rate"] == pytest.approx(np.mean(ok))
        if errs:
            mean = np.mean(errs, axis=0)
            for i, c in enumerate(("lat", "z", "yaw", "pitch", "roll")):
                assert row[c] == pytest.approx(mean[i], rel=1e-5, abs=1e-7)


@needs_checkpoint
def test_rerun_reuses_every_stage(run):
    out, rep, _ = run
    logs: list[str] = []
    rep2 = reproduce(out, CFG, progress=False, log=logs.append)
    text = "\n".join(logs)
    assert "reusing" in text and "simulating" not in text and "network perception over" not in text
    assert rep2["table1"] == rep["table1"] and rep2["table2"] == rep["table2"]


@needs_checkpoint
def test_missing_checkpoint_is_a_clear_error(tmp_path):
    from sparseloc.errors import InputError

    with pytest.raises(InputError, match="nope.pt"):
        reproduce(tmp_path, ReproduceConfig(checkpoint=str(tmp_path / "nope.pt")), progress=False, log=lambda s: None)


@needs_checkpoint
def test_a_stage_recomputes_when_a_source_byte_changes(tmp_path):
    """The stage cache is keyed on the code: a copy of the package with one byte changed has
    another digest, and a stage cached under the old one runs again (and only then)."""
    import shutil
    from pathlib import Path

    import sparseloc

    pkg = tmp_path / "sparseloc"
    shutil.copytree(Path(sparseloc.__file__).parent, pkg, ignore=shutil.ignore_patterns("__pycache__", "weights"))
    before = code_digest(pkg)
    assert before == code_digest(Path(sparseloc.__file__).parent)
    out = tmp_path / "out"
    out.mkdir()
    calls = []

    def stage():
        calls.append(1)
        (out / "result.txt").write_text(str(len(calls)))

    def run(code):
        return Stages(StageCache(out), lambda s: None, code).run(
            "network", {"seed": 1}, [out / "result.txt"], stage, step="[1/1]", doing="computing", what="result")

    assert run(before) and not run(before)           # computed once, then reused
    src = pkg / "backend" / "localizer.py"
    src.write_bytes(src.read_bytes().replace(b"window: int = 10", b"window: int = 11", 1))
    after = code_digest(pkg)
    assert after != before
    assert run(after) and len(calls) == 2             # the code changed: recomputed
    assert not run(after)
