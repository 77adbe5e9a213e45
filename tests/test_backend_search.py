"""The global pose search of one image (sparseloc.backend.search): its vectorised pieces against
the one-pose code, the road-plane snap, and the search against the local solver alone."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sparseloc.backend.factors import ground_error, lane_border_error
from sparseloc.backend.localizer import LocalizerConfig, localize_single_frame
from sparseloc.backend.ways import best_way, in_view
from sparseloc.backend.occlusion import on_road
from sparseloc.backend.search import (
    SearchConfig,
    border_fit,
    ego_lane_cost,
    global_search,
    hypothesis_grid,
    hypothesis_poses,
    occlusion_mask,
    project_many,
    score_poses,
    snap_to_plane,
    visible_cost,
)
from sparseloc.costmap import CostMapConfig, build_costmap
from sparseloc.experiments.single_frame import perturbations, prior_sigma_for
from sparseloc.geometry import as_pose3, matrices_from_xyz_ypr, pose_error
from sparseloc.sim.oracle import OraclePerception

CFG = LocalizerConfig(costmap_config=CostMapConfig(scale=0.5))


def test_vectorised_projection_and_score_equal_the_one_pose_code(drive):
    seq, _, index = drive
    k = len(seq) // 2
    per = OraclePerception(seq, index, seed=0)(k, seq.images[k])
    cm = build_costmap(per, "d+", CFG.costmap_config)
    T_gt = seq.T_world_vehicle[k]
    pts = index.visible(T_gt, seq.camera, 45.0).points
    poses = T_gt[None] @ perturbations(5, 0.8, 4.0, seed=3)
    uv, z = project_many(pts, poses, seq.camera)
    scores = score_poses(pts, poses, seq.camera, cm.sample, cm.cap, 4.0, 3.0)
    for h, T in enumerate(poses):
        proj = seq.camera.project(pts, T)
        front = proj.depth > 1.0
        np.testing.assert_allclose(uv[h][front], proj.uv[front], atol=1e-9)
        np.testing.assert_allclose(z[h], proj.depth, atol=1e-9)
        r, _ = lane_border_error(as_pose3(T), pts, seq.camera, cm.sample, cm.cap, 4.0, 3.0)
        assert scores[h] == pytest.approx(float(np.sum(r**2)), rel=1e-9)
    mean, n = visible_cost(index.points, poses, seq.camera, cm, 4.0, 3.0, CFG.border_range, CFG.image_margin)
    for h, T in enumerate(poses):      # each pose on its own visible set, as the local solver takes it
        own = index.visible(T, seq.camera, max_range=CFG.border_range, margin=CFG.image_margin).points
        r, _ = lane_border_error(as_pose3(T), own, seq.camera, cm.sample, cm.cap, 4.0, 3.0)
        assert n[h] == len(own) and mean[h] == pytest.approx(float(np.mean(r**2)), rel=1e-9)
    assert np.argmin(score_poses(pts, np.concatenate([T_gt[None], poses]), seq.camera, cm.sample, cm.cap,
                                 4.0, 3.0)) == 0


def _junction_frames(seq, index, config, min_points=20):
    """Frames at junctions: the true pose sees at least ``min_points`` of a way's unpainted
    bounds, and fewer than 40 painted border points within 15 m."""
    out = []
    for k in range(5, len(seq) - 5):
        T = seq.T_world_vehicle[k]
        lane = int(index.lanelets_at(T[None])[0])
        vis = index.visible(T, seq.camera, max_range=config.border_range, margin=config.image_margin)
        ways = index.ways_ahead(lane) if lane >= 0 else ()
        if (vis.depth < 15).sum() < 40 and any(in_view(P, seq.camera, T, config)[0].sum() >= min_points for P in ways):
            out.append(k)
    return out


def test_border_fit_takes_the_way_that_fits_best_as_one_pose_at_a_time_would(drive):
    """Poses around a junction: ``border_fit``'s mean is, pose by pose, the least mean robust
    cost (``lane_border_error``) of the pose's visible border points together with one way's
    unpainted bounds in view (projected one pose at a time), over the ways in view — and the
    way ``best_way`` picks for the LM stages is that one. Without the map (or with
    ``route_bounds`` off) it is ``visible_cost``."""
    seq, _, index = drive
    k = _junction_frames(seq, index, CFG)[5]
    per = OraclePerception(seq, index, seed=0)(k, seq.images[k])
    cm = build_costmap(per, "d+", CFG.costmap_config)
    poses = seq.T_world_vehicle[k][None] @ perturbations(12, 0.8, 4.0, seed=4)
    mean, n = border_fit(index.points, poses, seq.camera, cm, 4.0, CFG, index=index)
    plain = visible_cost(index.points, poses, seq.camera, cm, 4.0, 3.0, CFG.border_range, CFG.image_margin)
    for got in (border_fit(index.points, poses, seq.camera, cm, 4.0, CFG),
                border_fit(index.points, poses, seq.camera, cm, 4.0, LocalizerConfig(route_bounds=False,
                           costmap_config=CFG.costmap_config), index=index)):
        np.testing.assert_array_equal(got[0], plain[0])
    changed = 0
    for h, T in enumerate(poses):
        own = index.visible(T, seq.camera, max_range=CFG.border_range, margin=CFG.image_margin).points
        lane = int(index.lanelets_at(T[None])[0])
        c = seq.camera.T_world_camera(T)[:2, 3]
        fits = []
        for P in index.ways_ahead(lane) if lane >= 0 else ():
            keep = [i for i in range(len(P)) if seq.camera.project(P[i:i + 1], T, margin=CFG.image_margin).valid[0]
                    and np.hypot(*(P[i, :2] - c)) <= CFG.border_range]
            if keep:
                r, _ = lane_border_error(as_pose3(T), np.concatenate([own, P[keep]]), seq.camera, cm.sample,
                                         cm.cap, 4.0, 3.0)
                fits.append((float(np.mean(r**2)), len(own) + len(keep), P))
        if not fits:
            assert mean[h] == plain[0][h] and n[h] == len(own)
            continue
        want, count, way = min(fits, key=lambda f: f[0])
        assert mean[h] == pytest.approx(want, rel=1e-9) and n[h] == count
        assert np.array_equal(best_way(index, seq.camera, T, own, cm, 4.0, CFG), way)
        changed += 1
    assert changed >= 8                 # most poses see a way there


def test_each_pose_drops_the_points_the_image_hides_as_the_occlusion_filter_does(drive):
    """visible_cost with the image's occlusion mask: per pose, the points the one-pose occlusion
    filter (on_road at that pose's pixels) keeps — no more, no fewer, and the same mean."""
    seq, _, index = drive
    k = len(seq) // 3
    per = OraclePerception(seq, index, seed=0)(k, seq.images[k])
    cm = build_costmap(per, "d+", CFG.costmap_config)
    road = occlusion_mask(per, CFG)
    poses = seq.T_world_vehicle[k][None] @ perturbations(6, 1.0, 6.0, seed=4)
    mean, n = visible_cost(index.points, poses, seq.camera, cm, 4.0, 3.0, CFG.border_range, CFG.image_margin,
                           road=road)
    _, n_all = visible_cost(index.points, poses, seq.camera, cm, 4.0, 3.0, CFG.border_range, CFG.image_margin)
    dropped = 0
    for h, T in enumerate(poses):
        vis = index.visible(T, seq.camera, max_range=CFG.border_range, margin=CFG.image_margin)
        keep = on_road(vis.uv, per, CFG.occlusion_px)
        np.testing.assert_array_equal(road(vis.uv), keep)
        own = vis.points[keep]
        r, _ = lane_border_error(as_pose3(T), own, seq.camera, cm.sample, cm.cap, 4.0, 3.0)
        assert n[h] == len(own) and mean[h] == pytest.approx(float(np.mean(r**2)), rel=1e-9)
        dropped += n_all[h] - n[h]
    assert dropped > 0                                   # the filter does something on these poses
    assert occlusion_mask(per, LocalizerConfig(occlusion_px=0.0)) is None


def test_grid_spans_the_start_uncertainty_and_respects_its_cap():
    sigma = prior_sigma_for(1.0, 7.5)
    g = hypothesis_grid(sigma, SearchConfig())
    assert np.any(np.all(g == 0, axis=1))                       # the start itself
    assert g[:, 1].max() >= 2.5 * sigma[4] - 1e-9 and np.degrees(g[:, 3].max()) >= 2.5 * np.degrees(sigma[2]) - 1e-6
    assert np.all(g[:, 2] == 0) and np.all(g[:, 5] == 0)         # z and roll are left to the solver
    small = hypothesis_grid(sigma, SearchConfig(max_hypotheses=200))
    assert len(small) <= 200 and small[:, 1].max() >= 2.5 * sigma[4] - 0.5
    assert np.all(hypothesis_grid(sigma, ground=True)[:, 4] == 0)   # pitch from the road plane
    T = hypothesis_poses(np.eye(4), np.array([[1.0, 2.0, 0, 0.1, 0.0, 0]]))[0]
    np.testing.assert_allclose(T, matrices_from_xyz_ypr(np.array([[1.0, 2.0, 0]]), np.array([[0.1, 0, 0]]))[0])


def test_snap_puts_poses_on_the_plane_and_keeps_their_heading():
    rng = np.random.default_rng(0)
    n = np.array([0.05, -0.03, 1.0])
    n /= np.linalg.norm(n)
    d = -2.0
    T = matrices_from_xyz_ypr(rng.normal(size=(6, 3)) * 5, rng.normal(size=(6, 3)) * [1.0, 0.1, 0.1])
    S = snap_to_plane(T, n, d)
    for a, b in zip(T, S):
        e, _ = ground_error(as_pose3(b), n, d)
        np.testing.assert_allclose(e, 0.0, atol=1e-12)
        np.testing.assert_allclose(b[:3, :3] @ b[:3, :3].T, np.eye(3), atol=1e-12)
        ha, hb = a[:3, 0] - (a[:3, 0] @ n) * n, b[:3, 0]
        assert np.dot(ha / np.linalg.norm(ha), hb) == pytest.approx(1.0)


def test_search_recovers_starts_the_local_solver_alone_loses(drive):
    """Oracle perception, starts ±1 m / ±7.5° off, both on the road plane: the search succeeds
    (|lat| < 0.5 m, |yaw| < 2.5°) clearly more often than the LM stages alone (measured 36 vs
    23 of 40), and its ``confident`` flag separates right answers from doubtful ones (29 of 31
    confident ones right, 7 of the other 9)."""
    seq, _, index = drive
    orc = OraclePerception(seq, index, seed=0)
    ks = np.linspace(10, len(seq) - 10, 40).round().astype(int)
    D = perturbations(len(ks), 1.0, 7.5, seed=5)
    prior = prior_sigma_for(1.0, 7.5)
    ok = {"local": 0, "search": 0}
    confident_right = confident = 0
    for i, k in enumerate(ks):
        per = orc(int(k), seq.images[k])
        T_gt = seq.T_world_vehicle[k]
        T_loc, _, _ = localize_single_frame(index, seq.camera, per, T_gt @ D[i], CFG, prior_sigma=prior,
                                            ground=True)
        res = global_search(index, seq.camera, per, T_gt @ D[i], prior, CFG, ground=True)
        for name, T in (("local", T_loc), ("search", res.T_world_vehicle)):
            e = pose_error(T_gt, T)
            good = abs(e.lat) < 0.5 and abs(np.degrees(e.yaw)) < 2.5
            ok[name] += good
            if name == "search" and res.confident:
                confident += 1
                confident_right += good
        assert res.covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(res.covariance) > 0)
        assert res.hypotheses > 100 and res.points > 0
    assert ok["search"] >= ok["local"] + 8, ok
    assert ok["search"] >= 33, ok
    # the flag means something: confident answers are right, and more often than the others
    assert confident >= 15 and confident_right >= 0.9 * confident, (confident_right, confident)
    assert (ok["search"] - confident_right) / max(len(ks) - confident, 1) < confident_right / confident, (
        ok, confident_right, confident)


def test_the_ways_unpainted_bounds_place_single_images_at_junctions(drive):
    """At junctions the map's painted borders are far or few and the image's direct area
    shows the route's way: with its unpainted bounds (``route_bounds``, the default) the search
    succeeds from ±1 m / ±7.5° starts far more often than with the painted borders alone
    (measured 28 against 16 of 30 trials)."""
    seq, _, index = drive
    orc = OraclePerception(seq, index, seed=0)
    ks = _junction_frames(seq, index, CFG)
    ks = ks[:: max(1, len(ks) // 30)][:30]
    D, prior = perturbations(len(ks), 1.0, 7.5, seed=5), prior_sigma_for(1.0, 7.5)
    ok = {}
    for on in (False, True):
        cfg = LocalizerConfig(costmap_config=CFG.costmap_config, route_bounds=on)
        ok[on] = 0
        for i, k in enumerate(ks):
            T_gt = seq.T_world_vehicle[k]
            res = global_search(index, seq.camera, orc(int(k), seq.images[k]), T_gt @ D[i], prior, cfg, ground=True)
            e = pose_error(T_gt, res.T_world_vehicle)
            ok[on] += abs(e.lat) < 0.5 and abs(np.degrees(e.yaw)) < 2.5
    assert len(ks) == 30 and ok[True] >= 25 and ok[True] >= ok[False] + 6, ok


def test_single_frame_command_reports_what_an_independent_loop_measures(drive, tmp_path):
    """`sparseloc single-frame --json` with the paper's protocol (local solver, no road plane, the
    map's visible borders alone) against a loop written here: the same starts, the success
    counted from the poses; with --compare D from the same starts and the per-trial pairs."""
    from click.testing import CliRunner

    from sparseloc.cli import main

    seq, _, index = drive
    r = CliRunner().invoke(main, ["single-frame", "--sequence", str(seq.root), "--oracle", "--noise", "0.5", "2.5",
                                  "--trials", "12", "--frames", "6", "--method", "local", "--no-ground",
                                  "--no-route-bounds", "--compare", "--seed", "4", "--json", "--threads", "1"])
    assert r.exit_code == 0, r.output
    got = json.loads(r.output.strip().splitlines()[-1])
    ks = sorted(set(np.linspace(0, len(seq) - 1, 6).round().astype(int).tolist()))
    orc = OraclePerception(seq, index, seed=4)
    per = {k: orc(k, seq.images[k]) for k in ks}
    D = perturbations(12, 0.5, 2.5, seed=4)
    good, lat = {"d+": [], "d": []}, []
    for costmap in good:
        for i in range(12):
            k = ks[i % len(ks)]
            T, _, _ = localize_single_frame(index, seq.camera, per[k], seq.T_world_vehicle[k] @ D[i],
                                            LocalizerConfig(costmap=costmap, route_bounds=False),
                                            prior_sigma=prior_sigma_for(0.5, 2.5))
            e = np.linalg.inv(seq.T_world_vehicle[k]) @ T
            yaw = np.degrees(np.arctan2(e[1, 0], e[0, 0]))
            good[costmap].append(abs(e[1, 3]) < 0.5 and abs(yaw) < 2.5)
            if good[costmap][-1] and costmap == "d+":
                lat.append(abs(e[1, 3]))
    assert got["frames"] == len(ks) and got["trials"] == 12 and got["method"] == "local" and not got["ground"]
    assert not got["route_bounds"]
    assert got["success_rate"] == pytest.approx(np.mean(good["d+"]))
    assert got["lat"] == pytest.approx(np.mean(lat), rel=1e-6)
    assert got["median_seconds"] > 0
    assert got["costmap"] == "D+" and got["other"]["costmap"] == "D"
    assert got["other"]["success_rate"] == pytest.approx(np.mean(good["d"]))
    pairs = np.array(good["d+"], float) - np.array(good["d"], float)
    assert got["paired"]["diff"] == pytest.approx(pairs.mean())
    assert (got["paired"]["dplus_only"], got["paired"]["d_only"]) == (int(np.sum(pairs > 0)), int(np.sum(pairs < 0)))
    assert got["paired"]["se"] == pytest.approx(pairs.std(ddof=1) / np.sqrt(12))


@pytest.mark.parametrize("args, message", [
    (["--noise", "0", "5"], "--noise must be two positive numbers"),
    (["--noise", "1", "5", "--trials", "0"], "--trials must be at least 1"),
    (["--noise", "1", "5", "--checkpoint", "x.pt"], "choose one perception"),
])
def test_single_frame_command_refuses_bad_input(drive, args, message):
    from click.testing import CliRunner

    from sparseloc.cli import main

    seq, _, _ = drive
    r = CliRunner().invoke(main, ["single-frame", "--sequence", str(seq.root), "--oracle", *args])
    assert r.exit_code != 0 and message in r.output, r.output
    assert "Traceback" not in r.output


def _on_pixels_one_pose(P, T, camera, plane, ahead=(3.0, 25.0), max_side=6.0):
    """``plane``'s values at the (P,2) map points put on the pose's road plane, those in view
    ``ahead`` m in front and at most ``max_side`` m aside (PinholeCamera.project of world points)."""
    local = (np.c_[P - T[:2, 3], np.zeros(len(P))]) @ T[:3, :3]       # vehicle-frame x, y
    X = (T @ np.c_[local[:, 0], local[:, 1], np.zeros(len(P)), np.ones(len(P))].T).T[:, :3]
    proj = camera.project(X, T)
    h, w = plane.shape
    uv = np.round(proj.uv).astype(int)
    seen = ((local[:, 0] >= ahead[0]) & (local[:, 0] <= ahead[1]) & (np.abs(local[:, 1]) <= max_side)
            & (proj.depth > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h))
    return plane[uv[seen, 1], uv[seen, 0]]


def _ego_lane_cost_one_pose(index, T, camera, probs, min_points=3) -> float:
    """The same cost for one pose by another route: its lanelet by a scan of every centre point,
    the lanelets continuing it by comparing every lanelet's first centre point with its last
    (two steps on), the other lanes' points by brute-force distances, each point projected by
    PinholeCamera.project."""
    points, dirs, half, _ = index.lane_centres
    ids = index.lane_centre_ids
    heading = T[:2, 0] / np.linalg.norm(T[:2, 0])
    d = np.linalg.norm(points - T[:2, 3], axis=1)
    ok = (dirs @ heading >= np.cos(np.radians(30.0))) & (d <= half + 0.5)
    if not ok.any():
        return 1.0
    lane = ids[np.flatnonzero(ok)[np.argmin(d[ok])]]
    ends = {int(i): (np.flatnonzero(ids == i)[0], np.flatnonzero(ids == i)[-1]) for i in np.unique(ids)}
    reach = {int(lane)}
    for _ in range(2):
        reach |= {b for a in list(reach) for b, (f, _) in ends.items()
                  if b != a and np.linalg.norm(points[f] - points[ends[a][1]]) <= 1.0
                  and dirs[f] @ dirs[ends[a][1]] > np.cos(np.pi / 4)}
    own = _on_pixels_one_pose(points[ids == lane], T, camera, probs[0])
    cost = float(np.mean(1.0 - own)) if len(own) >= min_points else 0.5
    mine = points[np.isin(ids, list(reach))]
    far = np.array([np.min(np.linalg.norm(mine - q, axis=1)) > 2.0 for q in points]) & ~np.isin(ids, list(reach))
    other = _on_pixels_one_pose(points[far], T, camera, probs[1])
    return 0.5 * (cost + float(np.mean(1.0 - other))) if len(other) >= min_points else cost


def test_ego_lane_cost_tells_the_own_lane_from_the_neighbours(drive):
    """Oracle perception: the true pose's lane centre line lies on "direct" pixels; one lane over
    (3.5 m either side) it does not, and a pose turned round stands in no lane of its heading.
    Where the lane beside is one of the same direction (its pose centred in it, its own line
    straight ahead like the truth's) the lanes beside each pose tell them apart: the truth costs
    less in most such frames. The vectorised cost equals a one-pose computation through
    PinholeCamera.project."""
    seq, _, index = drive
    orc = OraclePerception(seq, index, seed=0)
    offsets = matrices_from_xyz_ypr(np.array([[0, 0, 0], [0, 3.5, 0], [0, -3.5, 0], [0, 0, 0]], float),
                                    np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0], [np.pi, 0, 0]]))
    ks = np.linspace(10, len(seq) - 10, 12).round().astype(int)
    low = better = no_lane = same_way = same_way_better = 0
    for k in ks:
        per = orc(int(k), seq.images[k])
        T = seq.T_world_vehicle[k] @ offsets
        c = ego_lane_cost(index, T, seq.camera, per.probs)
        ref = [_ego_lane_cost_one_pose(index, t, seq.camera, per.probs) for t in T]
        np.testing.assert_allclose(c, ref, atol=1e-6)     # P(direct) is float32
        lanes = index.lanelets_at(T)
        assert lanes[0] >= 0
        low += c[0] < 0.3
        better += c[0] + 0.2 < min(c[1], c[2])
        no_lane += c[3] == 1.0
        for j in (1, 2):
            same_way += lanes[j] >= 0
            same_way_better += bool(lanes[j] >= 0 and c[0] + 0.02 < c[j])
    assert low >= 8 and better >= 4 and no_lane >= 9, (low, better, no_lane)
    assert same_way >= 6 and same_way_better >= 2 * same_way / 3, (same_way, same_way_better)
