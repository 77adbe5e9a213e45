"""Recovery from a poor start and from a lost lane (sparseloc.run, sparseloc.backend.search):
the GNSS-grade start found again by the global search, the lane check against known offsets,
the odometry teleport of --inject-jump, and the pose graph repairing it."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from sparseloc.backend.hypotheses import HypothesesConfig, StartHypotheses, label, offset_poses, offsets
from sparseloc.backend.localizer import DEFAULT_PRIOR_SIGMA, Localizer, LocalizerConfig, localize_single_frame
from sparseloc.backend.search import SearchConfig, check_lane, global_search
from sparseloc.backend.start import aligned_start, searched_start
from sparseloc.datasets import sequence_odometry, step_sigmas
from sparseloc.errors import InputError
from sparseloc.geometry import matrices_from_xyz_ypr, pose_error
from sparseloc.observation import PerceptionOutput
from sparseloc.run import RecoveryConfig, gnss_noise, initial_pose, inject_jump, localize_sequence
from sparseloc.sim.oracle import OraclePerception


def test_gnss_noise_and_the_teleport_change_only_what_they_say(drive):
    seq, _, _ = drive
    s = gnss_noise(3.0, 10.0)
    np.testing.assert_allclose(s[[2, 3, 4]], [np.radians(10.0), 3.0, 3.0])
    np.testing.assert_allclose(s[[0, 1, 5]], (DEFAULT_PRIOR_SIGMA / 2)[[0, 1, 5]])
    odo, _, _ = sequence_odometry(seq, 0)
    t = float(odo.t_to[40])
    jumped = inject_jump(odo, t, 0.5, -4.0)
    changed = np.flatnonzero(np.any(np.abs(jumped.deltas - odo.deltas) > 0, axis=(1, 2)))
    assert changed.tolist() == [40]
    # the extra motion is (0.5, -4) m in the frame the step ends in
    np.testing.assert_allclose(np.linalg.inv(odo.deltas[40]) @ jumped.deltas[40][:, 3], [0.5, -4.0, 0, 1], atol=1e-12)
    with pytest.raises(InputError, match="no odometry step ends"):
        inject_jump(odo, t + 0.01, 0, 4)


def test_lane_check_sees_a_neighbouring_lane_and_not_the_true_one(drive):
    """Oracle perception: at the true pose no check disagrees; 3.5 m beside it (one lane over)
    most checks point back by -3.5 m (measured 0 of 12 and 8 of 12)."""
    seq, _, index = drive
    orc = OraclePerception(seq, index, seed=0)
    J = matrices_from_xyz_ypr(np.array([[0.0, 3.5, 0.0]]), np.zeros((1, 3)))[0]
    cfg, rec = LocalizerConfig(), RecoveryConfig()
    false_alarms = found = 0
    ks = np.linspace(10, len(seq) - 10, 12).round().astype(int)
    for k in ks:
        per = orc(int(k), seq.images[k])
        T = seq.T_world_vehicle[k]
        a = check_lane(index, seq.camera, per, T, cfg, min_shift_m=rec.min_shift_m, ratio=rec.ratio)
        b = check_lane(index, seq.camera, per, T @ J, cfg, min_shift_m=rec.min_shift_m, ratio=rec.ratio)
        false_alarms += a.disagrees
        found += b.disagrees and abs(b.shift_m + 3.5) < 0.3 and abs(pose_error(T, b.T_world_vehicle).lat) < 0.3
    assert false_alarms == 0
    assert found >= 7, found


def test_a_teleport_is_repaired_and_a_clean_drive_is_left_alone(drive):
    """4 m sideways in the odometry at frame 100: a lane race started and decided within 5 s, its
    rival (a pose graph from the check's pose) kept, and from the decision on under 0.3 m (the
    estimate the window's until then); the same drive without it: no re-initialisation."""
    seq, hd, index = drive
    cfg = LocalizerConfig()
    orc = OraclePerception(seq, index, seed=0)
    hit = localize_sequence(seq, hd, orc, cfg, progress=False, recovery=RecoveryConfig(), jump=(100, 0.0, 4.0))
    assert len(hit.reinitialisations) == 1
    r = hit.reinitialisations[0]
    assert 100 <= r["frame"] < r["decided_frame"] and "fitted the images better" in r["reason"]
    assert seq.timestamps[r["decided_frame"]] - seq.timestamps[100] <= 5.0
    lat = np.abs(pose_error(seq.T_world_vehicle, hit.poses).lat)
    assert lat[99] < 0.3 and np.all(lat[100:r["decided_frame"]] > 3.0)   # a lane over until the race is decided
    assert np.all(lat[r["decided_frame"]:r["decided_frame"] + 50] < 0.3)
    clean = localize_sequence(seq, hd, OraclePerception(seq, index, seed=0), cfg, progress=False,
                              recovery=RecoveryConfig())
    assert clean.reinitialisations == ()


def _head(seq, n: int):
    """The first ``n`` frames of a sequence (its odometry steps among them)."""
    odo = seq.odometry
    if odo is not None:
        keep = odo.t_to <= seq.timestamps[n - 1] + 1e-9
        odo = dataclasses.replace(odo, t_from=odo.t_from[keep], t_to=odo.t_to[keep], deltas=odo.deltas[keep])
    return dataclasses.replace(seq, timestamps=seq.timestamps[:n], images=seq.images[:n],
                               T_world_vehicle=seq.T_world_vehicle[:n], scene=seq.scene[:n], odometry=odo)


@pytest.mark.parametrize("seed", [0, 1])
def test_one_misleading_first_image_does_not_decide_the_start(drive, seed):
    """The first image's perception shifted 70 px sideways (what a pose 5° off in yaw would see;
    the rest of the drive as it is): the search on it alone puts the start off (measured 4.7° in
    yaw; 0.99 m laterally), the default start (the search on each of the first five images, the
    least summed objective over all five kept) within 1° and 0.3 m (0.5° / 0.16 m; 0.2° / 0.05 m)."""
    seq, _, index = drive
    orc = OraclePerception(seq, index, seed=seed)
    p0 = orc(0, seq.images[0])
    bad = PerceptionOutput(np.roll(p0.probs, 70, axis=2), np.roll(p0.uncertainty, 70, axis=1), p0.detections)
    T0, noise = initial_pose(seq, seed)
    cfg = LocalizerConfig()
    odo, _, _ = sequence_odometry(seq, seed)
    step_of = {round(float(t), 6): i for i, t in enumerate(odo.t_to)}
    alone = global_search(index, seq.camera, bad, T0, noise, cfg, SearchConfig(lane_weight=1.0)).T_world_vehicle
    start = aligned_start(index, seq, cfg, bad, T0, noise, odo, step_of, 5, lambda k: orc(k, seq.images[k]), 1.0)
    e_alone, e = pose_error(seq.T_world_vehicle[0], alone), pose_error(seq.T_world_vehicle[0], start)
    assert abs(np.degrees(e_alone.yaw)) > 2.0 or abs(e_alone.lat) > 0.5, e_alone
    assert abs(np.degrees(e.yaw)) < 1.0 and abs(e.lat) < 0.3, e


def test_a_gnss_grade_start_is_found_by_the_search(drive):
    """3 m / 10° start noise, seeds the images decide (of 20 seeds the search over the first five
    frames was right in 17 with the ego-lane term, 7 on the borders alone): the searched start stays within
    0.3 m laterally over the first 12 s; the local solver's alignment of the same start on the
    first image does not."""
    seq, hd, index = drive
    seq = _head(seq, 60)
    cfg = LocalizerConfig()
    noise = gnss_noise(3.0, 10.0)
    for seed in (4, 6):
        T0, _ = initial_pose(seq, seed, noise)
        e0 = pose_error(seq.T_world_vehicle[0], T0)
        assert abs(e0.lat) > 0.75 or abs(np.degrees(e0.yaw)) > 5.0      # a start well off
        orc = OraclePerception(seq, index, seed=seed)
        run = localize_sequence(seq, hd, orc, cfg, seed=seed, progress=False, init_noise=noise, search_start=True)
        lat = np.abs(pose_error(seq.T_world_vehicle, run.poses).lat)
        assert np.all(lat < 0.3), lat[:10]
        local = localize_single_frame(index, seq.camera, orc(0, seq.images[0]), T0, cfg, prior_sigma=noise)[0]
        assert abs(pose_error(seq.T_world_vehicle[0], local).lat) > 1.0


def test_markings_seen_from_the_lane_beside_do_not_move_the_gnss_grade_start(drive):
    """The first image's lane markings as seen from 3.5 m to the left (one lane over; its classes
    and the rest of the drive as they are), a 3 m / 10° fix. The markings fall on the true lane's
    centre line, where the ego-lane term once read its whole evidence: the search on that image
    alone went 3 m off (measured -3.03 m). The term now also reads the lanes beside each pose;
    the search on that image alone (measured -0.15 m) and the searched start (all five images
    compared) keep the true lane."""
    seq, _, index = drive
    seed, cfg, noise = 0, LocalizerConfig(), gnss_noise(3.0, 10.0)
    aside = seq.T_world_vehicle.copy()
    aside[0] = aside[0] @ matrices_from_xyz_ypr(np.array([[0.0, 3.5, 0.0]]), np.zeros((1, 3)))[0]
    bad = OraclePerception(dataclasses.replace(seq, T_world_vehicle=aside), index, seed=seed)(0, seq.images[0])
    orc = OraclePerception(seq, index, seed=seed)
    T0, _ = initial_pose(seq, seed, noise)
    odo, _, _ = sequence_odometry(seq, seed)
    step_of = {round(float(t), 6): i for i, t in enumerate(odo.t_to)}
    alone = global_search(index, seq.camera, bad, T0, noise, cfg, SearchConfig(lane_weight=1.0, search_lon=True),
                          ground=True)
    assert abs(pose_error(seq.T_world_vehicle[0], alone.T_world_vehicle).lat) < 0.5
    start, _ = searched_start(index, seq, cfg, bad, T0, noise, odo, step_of, 5, lambda k: orc(k, seq.images[k]), 1.0)
    e = pose_error(seq.T_world_vehicle[0], start)
    assert abs(e.lat) < 0.3 and abs(np.degrees(e.yaw)) < 1.0, e


def test_a_searched_start_off_the_map_falls_back_to_the_fix_or_is_refused(drive, monkeypatch, capsys):
    """The search's start 2 km away: the run starts from the fix itself and says so; with the
    fix off the map too (3 km of noise) it stops before the first frame, naming both."""
    import sparseloc.run as run

    seq, hd, index = drive
    seq = _head(seq, 15)
    far = matrices_from_xyz_ypr(np.array([[2000.0, 0.0, 0.0]]), np.zeros((1, 3)))[0]
    monkeypatch.setattr(run, "searched_start", lambda *a, **k: (seq.T_world_vehicle[0] @ far, False))
    orc = OraclePerception(seq, index, seed=0)
    noise = gnss_noise(3.0, 10.0)
    res = localize_sequence(seq, hd, orc, LocalizerConfig(), seed=0, progress=False, init_noise=noise,
                            search_start=True)
    assert "the search found (--init-sigma) leaves the map's roads; starting from the fix itself" in capsys.readouterr().err
    T0, _ = initial_pose(seq, 0, noise)
    assert np.linalg.norm(res.poses[0][:3, 3] - T0[:3, 3]) < 10.0        # near the fix, not 2 km away
    with pytest.raises(InputError, match=r"the search found \(--init-sigma\): .*; from the fix itself: .*outside the map"):
        localize_sequence(seq, hd, orc, LocalizerConfig(), seed=0, progress=False, search_start=True,
                          init_noise=gnss_noise(3000.0, 10.0))


@pytest.mark.parametrize("seed", [5, 9])
def test_the_ego_lane_term_picks_the_start_the_borders_cannot(drive, seed):
    """Seeds where the searched start on the lane borders alone lands a lane over (3.2 m, the yaw
    right: the two lanes' borders look alike) and the ego-lane term (P(direct) on the pose's own
    lane) finds the true one (the searched start itself: no start hypotheses)."""
    seq, hd, index = drive
    seq = _head(seq, 15)
    lat = {}
    for w in (0.0, 1.0):
        run = localize_sequence(seq, hd, OraclePerception(seq, index, seed=seed), LocalizerConfig(), seed=seed,
                                progress=False, init_noise=gnss_noise(3.0, 10.0), search_start=True,
                                recovery=RecoveryConfig(check_every=0, lane_weight=w, hypotheses=None))
        lat[w] = float(np.ravel(pose_error(seq.T_world_vehicle[:1], run.poses[:1]).lat)[0])
    assert abs(lat[0.0]) > 2.5 and abs(lat[1.0]) < 0.5, lat


def test_offset_poses_move_the_pose_in_its_own_frame():
    T = matrices_from_xyz_ypr(np.array([[10.0, -3.0, 0.5]]), np.radians([[30.0, 2.0, -1.0]]))[0]
    offs = [(-4.0, 0.0), (0.0, 0.0), (2.5, -3.5)]
    for (a, d), Ts in zip(offs, offset_poses(T, offs)):
        np.testing.assert_allclose(Ts[:3, :3], T[:3, :3], atol=1e-12)
        np.testing.assert_allclose(Ts[:3, 3], T[:3, 3] + a * T[:3, 0] + d * T[:3, 1], atol=1e-12)   # x ahead, y left
    assert offsets(HypothesesConfig(shifts_m=(-1.0, 1.0), lateral_m=(3.5,), lateral_along_m=(0.0,))) == [
        (-1.0, 0.0), (1.0, 0.0), (0.0, 3.5)]
    assert label((2.0, 0.0)) == "+2 m along" and label((0.0, -3.5)) == "+0 m along, -3.5 m across"


@pytest.mark.parametrize("off,config,truth", [
    ((4.0, 0.0), HypothesesConfig(shifts_m=(-4.0, 0.0, 4.0), lateral_m=()), "-4 m along"),
    ((0.0, 3.5), HypothesesConfig(shifts_m=(0.0,), lateral_m=(-3.5,), lateral_along_m=(0.0,)), "+0 m along, -3.5 m across"),
])
def test_start_hypotheses_keep_the_one_the_images_fit(drive, off, config, truth):
    """The first pose 4 m ahead of the truth, or 3.5 m to its left (a lane over): one pose graph
    from there runs more than 0.3 m aside in the first 30 s (measured: up to 3.1 m from the start
    ahead, 6.4 m from the one aside); the hypotheses keep the one at the truth (decided at frame 4 / 5) and drop
    the others for their fit, and from then on the estimate is that hypothesis's own pose graph's
    (within 0.12 m laterally)."""
    seq, hd, index = drive
    seq = _head(seq, 150)
    cfg = LocalizerConfig()
    T_off = offset_poses(seq.T_world_vehicle[0], [off])[0]
    orc = OraclePerception(seq, index, seed=0)
    odo, model, _ = sequence_odometry(seq, 0)
    step_of = {round(float(t), 6): i for i, t in enumerate(odo.t_to)}
    sig = step_sigmas(odo, model)
    single, back = Localizer(hd, seq.camera, cfg, index), Localizer(hd, seq.camera, cfg, index)
    single.initialize(seq.timestamps[0], T_off, DEFAULT_PRIOR_SIGMA)
    back.initialize(seq.timestamps[0], seq.T_world_vehicle[0], DEFAULT_PRIOR_SIGMA)
    hyps = StartHypotheses.start(lambda: Localizer(hd, seq.camera, cfg, index), index, seq.timestamps[0], T_off,
                                 DEFAULT_PRIOR_SIGMA, config)
    lat_single, lat_hyp, resolved_at = [], [], None
    for k in range(len(seq)):
        t = float(seq.timestamps[k])
        i = step_of.get(round(t, 6))
        delta, s = (odo.deltas[i], sig[i]) if (k > 0 and i is not None) else (None, None)
        p = orc(k, seq.images[k])
        lat_single.append(pose_error(seq.T_world_vehicle[k], single.step(t, p, delta, s).pose).lat)
        est, ref = hyps.step(t, p, delta, s), back.step(t, p, delta, s)
        lat_hyp.append(pose_error(seq.T_world_vehicle[k], est.pose).lat)
        if hyps.resolved:
            resolved_at = k if resolved_at is None else resolved_at
            np.testing.assert_allclose(est.pose, ref.pose, atol=1e-6)     # the kept one's own pose graph
    summary = hyps.summary()
    assert resolved_at is not None and summary["kept"] == truth, summary
    assert all(f"worse than {truth}" in r for _, r in hyps.dropped.values()), hyps.dropped
    lat_single, lat_hyp = np.abs(lat_single), np.abs(lat_hyp)
    assert lat_single[resolved_at:].max() > 0.3
    assert np.all(lat_hyp[resolved_at:] < 0.3), lat_hyp[resolved_at:].max()
    assert set(summary["dropped"]) == {label(o) for o in offsets(config)} - {truth}


def test_localize_init_sigma_writes_the_kept_hypothesis_pose_graph_from_the_first_frame(drive, tmp_path):
    """``localize --init-sigma``: metrics.json names the offsets tried, the one kept, why each
    other was dropped and those still undecided when the drive ended (this 40 s drive can end
    before the images tell neighbours 1 m apart along the road apart), and the trajectory written
    is, from frame 0, what a single pose graph from the searched start moved by the kept offset
    gives (the same run with that offset alone)."""
    from click.testing import CliRunner

    from sparseloc.__main__ import main
    from sparseloc.evaluation import read_tum

    seq, hd, index = drive
    seed = 2
    r = CliRunner().invoke(main, ["localize", "--sequence", str(seq.root), "--oracle", "--init-sigma", "3", "10",
                                  "--seed", str(seed), "--out", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    h = json.loads((tmp_path / "run" / "metrics.json").read_text())["start_hypotheses"]
    assert h["offsets_m"] == [list(o) for o in offsets(HypothesesConfig())]
    assert h["kept"] == label(tuple(h["kept_m"]))
    others = {label(tuple(o)) for o in h["offsets_m"]} - {h["kept"]}
    assert h["dropped"] and set(h["dropped"]) | set(h["undecided"]) == others
    assert all("worse than" in d["reason"] for d in h["dropped"].values())
    assert (h["decided_frame"] is None) == bool(h["undecided"])
    assert f"moved {h['kept']} fitted the images best" in r.output
    _, poses = read_tum(tmp_path / "run" / "trajectory.tum")
    n = 120        # the pose graph is causal: the first frames alone give the same poses
    along, across = h["kept_m"]
    alone = HypothesesConfig(shifts_m=(), lateral_m=(across,), lateral_along_m=(along,))
    only = localize_sequence(_head(seq, n), hd, OraclePerception(seq, index, seed=seed), LocalizerConfig(), seed=seed,
                             progress=False, init_noise=gnss_noise(3.0, 10.0), search_start=True,
                             recovery=RecoveryConfig(check_every=0, hypotheses=alone))
    np.testing.assert_allclose(poses[:n, :3, 3], only.poses[:, :3, 3], atol=1e-4)


class _Fixed:
    """A stand-in localizer whose pose is a fixed offset (its x, m) at every step."""

    def __init__(self, x: float):
        self.x, self.camera, self.config, self.scale, self.yaw_bias = x, None, None, 1.0, 0.0

    def step(self, timestamp, perception, odometry, odometry_sigma=None):
        from sparseloc.backend.localizer import PoseEstimate
        T = np.eye(4)
        T[0, 3] = self.x
        return PoseEstimate(timestamp, T, np.eye(6), 0, 0, 0.0, 0)



@pytest.mark.parametrize("rival_fit, incumbent, dropped_at, kept", [
    (0.0, (0.0, 0.0), 2, (2.0, 0.0)),      # 10 better per image: the window 30 behind at the third
    (9.0, (0.0, 0.0), 8, (0.0, 0.0)),      # 1 better: 9 behind when the 8 s pass, the window kept
    (9.0, None, 8, (2.0, 0.0)),            # without an incumbent the best is kept then
])
def test_a_lane_race_keeps_the_window_unless_the_rival_pulls_ahead_by_the_margin(monkeypatch, rival_fit, incumbent,
                                                                                 dropped_at, kept):
    """The window (x = 0) fits every image 10, the rival (x = 2 m) ``rival_fit``; margin 25, 8 s,
    one image a second. With the window as incumbent it is the estimate until it is dropped."""
    import sparseloc.backend.hypotheses as hyp

    monkeypatch.setattr(hyp, "image_fit", lambda index, camera, perception, T, *a: np.where(
        np.isclose(T[:, 0, 3], 0.0), 10.0, rival_fit))
    w, r = (0.0, 0.0), (2.0, 0.0)
    race = StartHypotheses({w: _Fixed(0.0), r: _Fixed(2.0)}, None, HypothesesConfig(margin=25.0, max_s=8.0),
                           0.0, {w: 0.0, r: 0.0}, incumbent=incumbent)
    xs = []
    for k in range(12):
        xs.append(race.step(float(k), object(), None).pose[0, 3])
        if race.resolved:
            break
    assert k == dropped_at and race.best == kept
    dropped = w if kept == r else r
    assert race.dropped[dropped][0] == dropped_at
    if incumbent is not None:       # the window's pose until the step that drops it
        assert xs == [0.0] * dropped_at + [kept[0]]
