"""The recovery measurements of docs/backend.md ("Recovery"): a GNSS-grade start found again, and
the lost-lane check's false alarms and repairs.

Usage:
  python docs/scripts/recovery_experiments.py start --drive DIR [--lane-weight 1] [--seeds 20] [--frames 15]
      oracle perception; per seed of a 3 m / 10° start: the first pose's error after the
      searched start (right: |lat| < 0.5 m and |yaw| < 2.5°), and how many of the seeds are right
  python docs/scripts/recovery_experiments.py check --drive DIR [--lane-weight 1] [--ratio 2]
      [--race-margin 90] [--race-s 8] [--jump FRAME,DX,DY [--trace]] [--cache DIR]
      [--init-sigma M DEG] [--seeds 1] [--first-seed 0] [--no-check]
      [--start-shifts S,S,... | none] [--start-lateral D,D | none] [--frames-of-check N]
      the whole drive with the lane check on: re-initialisations, MAE / max |lat| (with --jump:
      when |lat| is under 0.3 m again and the MAE lat over the 10 s from the jump); the shipped
      network's cached outputs with --cache (see backend_equivalence.py), else the oracle;
      --init-sigma also starts from a perturbed fix (search_start) and prints from when on the
      lateral error stays < 0.3 m, and the MAE lat after 10 s beside a start from the truth;
      --no-align starts the pose graph at the prior itself (no alignment with the first images)
      --start-shifts -4,-2,0,2,4 (or none) sets the start's hypotheses along the road (default:
      localize's, -4 ... +4 m in 1 m steps), --start-lateral -3.5,3.5 (or none) those a lane to
      either side; --frames-of-check N runs the first N frames only
  python docs/scripts/recovery_experiments.py lon-hypotheses --drive DIR --cache DIR --frames 200
      [--seeds 4] [--shifts -4,-2,0,2,4]
      the searched 3 m / 10° start moved along the road by each shift, each run through the first
      --frames frames; per hypothesis the image's fit along its own trajectory (the single-image
      objective without a prior plus the ego-lane term, every other frame, summed) and the MAE
      lat after 10 s: does the best-fitting hypothesis keep the lane?
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).parent))

import numpy as np  # noqa: E402

from sparseloc.backend.localizer import LocalizerConfig  # noqa: E402
from sparseloc.datasets import read_lyft_sequence  # noqa: E402
from sparseloc.errors import InputError  # noqa: E402
from sparseloc.geometry import pose_error  # noqa: E402
from sparseloc.maps import MapIndex, read_map  # noqa: E402
from sparseloc.run import RecoveryConfig, gnss_noise, localize_sequence, localize_sequence_multi  # noqa: E402
from sparseloc.sim.oracle import OraclePerception  # noqa: E402


def head(seq, n: int):
    """The first ``n`` frames of a sequence (its odometry steps among them)."""
    odo = seq.odometry
    keep = odo.t_to <= seq.timestamps[n - 1] + 1e-9
    odo = dataclasses.replace(odo, t_from=odo.t_from[keep], t_to=odo.t_to[keep], deltas=odo.deltas[keep])
    return dataclasses.replace(seq, timestamps=seq.timestamps[:n], images=seq.images[:n],
                               T_world_vehicle=seq.T_world_vehicle[:n], scene=seq.scene[:n], odometry=odo)


def start(args, seq, hd, index) -> None:
    seq = head(seq, args.frames)
    right = 0
    for seed in range(args.seeds):
        rec = RecoveryConfig(check_every=0, lane_weight=args.lane_weight)
        try:
            run = localize_sequence(seq, hd, OraclePerception(seq, index, seed=seed), LocalizerConfig(), seed=seed,
                                    progress=False, init_noise=gnss_noise(3.0, 10.0), search_start=True, recovery=rec)
        except InputError as e:          # the start found lies off the map
            print(f"seed {seed}: {e}")
            continue
        e = pose_error(seq.T_world_vehicle[:1], run.poses[:1])
        lat, yaw = float(np.ravel(e.lat)[0]), float(np.degrees(np.ravel(e.yaw)[0]))
        ok = abs(lat) < 0.5 and abs(yaw) < 2.5
        right += ok
        print(f"seed {seed}: lat {lat:+.2f} m, yaw {yaw:+.2f}°, {'right' if ok else 'wrong'}", flush=True)
    print(f"lane weight {args.lane_weight:g}: right in {right} of {args.seeds}")


def check(args, seq, hd, index) -> None:
    if args.cache:
        from backend_equivalence import CachedPerception
        per = CachedPerception(seq, args.cache / args.drive.name)
    hyp = RecoveryConfig.hypotheses
    if args.start_shifts is not None:
        hyp = None if args.start_shifts == "none" else dataclasses.replace(
            hyp, shifts_m=tuple(float(v) for v in args.start_shifts.split(",")))
    if args.start_lateral is not None and hyp is not None:
        hyp = dataclasses.replace(hyp, lateral_m=() if args.start_lateral == "none" else
                                  tuple(float(v) for v in args.start_lateral.split(",")))
    race = dataclasses.replace(RecoveryConfig.race, **{k: v for k, v in (("margin", args.race_margin),
                                                                          ("max_s", args.race_s)) if v is not None})
    rec = RecoveryConfig(lane_weight=args.lane_weight, hypotheses=hyp, race=race,
                         check_every=0 if args.no_check else RecoveryConfig.check_every,
                         ratio=args.ratio or RecoveryConfig.ratio)
    if args.frames_of_check:
        seq = head(seq, args.frames_of_check)
    jump = None if args.jump is None else (int(args.jump[0]), args.jump[1], args.jump[2])
    t = seq.timestamps - seq.timestamps[0]
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        p = per if args.cache else OraclePerception(seq, index, seed=seed)
        try:
            if args.no_align:
                run = localize_sequence_multi(seq, hd, p, {"e": LocalizerConfig()}, seed=seed, progress=False,
                                              recovery=rec, jump=jump, relocalize_first=False)["e"]
            else:
                run = localize_sequence(seq, hd, p, LocalizerConfig(), seed=seed, progress=False, recovery=rec,
                                        jump=jump, search_start=args.init_sigma is not None,
                                        init_noise=None if args.init_sigma is None else gnss_noise(*args.init_sigma))
        except InputError as e:     # the searched start off every road: localize refuses it
            print(f"seed {seed}: refused ({e})", flush=True)
            continue
        lat = np.abs(pose_error(seq.T_world_vehicle, run.poses).lat)
        reinit = ", ".join(f"frame {r['frame']} ({r['reason']})" for r in run.reinitialisations) or "none"
        line = f"seed {seed}: MAE lat {lat.mean():.3f} m, max {lat.max():.2f} m; re-initialisations: {reinit}"
        if run.lane_races:
            line += "; lane races (frame → decided, kept): " + ", ".join(
                f"{r['frame']}→{r['decided_frame']} {r['kept']}" for r in run.lane_races)
        if jump is not None:
            j = jump[0]
            back = next((i for i in range(j, len(lat)) if np.all(lat[i:i + 50] < 0.3)), None)
            first = next((i for i in range(j, len(lat)) if lat[i] < 0.3), None)
            line += (f"; first < 0.3 m {'never' if first is None else f'{t[first] - t[j]:.1f} s'} after the jump,"
                     f" MAE lat over the 10 s from it {lat[(t >= t[j]) & (t < t[j] + 10)].mean():.3f} m")
            if args.trace:
                print("  |lat| from the jump on:", " ".join(f"{v:.2f}" for v in lat[j:j + 40]))
            line += (f"; after the jump |lat| {lat[j]:.2f} m, < 0.3 m again "
                     + ("never" if back is None else f"{t[back] - t[j]:.1f} s later (frame {back})"))
        if args.init_sigma is not None:
            ref = localize_sequence(seq, hd, p, LocalizerConfig(), seed=seed, progress=False, recovery=rec)
            lat_ref = np.abs(pose_error(seq.T_world_vehicle, ref.poses).lat)
            rest = t >= 10.0
            good = next((i for i in range(len(lat)) if np.all(lat[i:] < 0.3) or np.all(lat[i:i + 50] < 0.3)), None)
            line += (f"; |lat| < 0.3 m from t = {'never' if good is None else f'{t[good]:.1f} s'}, MAE lat after"
                     f" 10 s {lat[rest].mean():.3f} m (from the truth {lat_ref[rest].mean():.3f} m)")
            h = run.start_hypotheses
            if h is not None:
                line += (f"; kept {h['kept']}, decided at frame {h['decided_frame']}"
                         + (f" ({'; '.join(h['undecided'])} undecided)" if h["undecided"] else ""))
        print(line, flush=True)


def lon_hypotheses(args, seq, hd, index) -> None:
    import sparseloc.backend.start as start_mod
    import sparseloc.run as run_mod
    from backend_equivalence import CachedPerception

    from sparseloc.backend.search import FINE_SIGMA_PX, candidate_points, lane_term, objective, occlusion_mask
    from sparseloc.costmap import build_costmap
    from sparseloc.geometry import matrices_from_xyz_ypr

    per = CachedPerception(seq, args.cache / args.drive.name)
    seq = head(seq, args.frames)
    cfg, searched = LocalizerConfig(), start_mod.searched_start
    t = seq.timestamps - seq.timestamps[0]
    fine = {}
    for seed in range(args.seeds):
        for dx in args.shifts:
            J = matrices_from_xyz_ypr(np.array([[dx, 0.0, 0.0]]), np.zeros((1, 3)))[0]
            run_mod.searched_start = lambda *a, J=J, **k: (lambda r: (r[0] @ J, r[1]))(searched(*a, **k))
            run = localize_sequence(seq, hd, per, cfg, seed=seed, progress=False, search_start=True,
                                    init_noise=gnss_noise(3.0, 10.0), recovery=RecoveryConfig(check_every=0, hypotheses=None))
            run_mod.searched_start = searched
            score = 0.0
            for k in range(0, len(seq), 2):
                p = per(k, None)
                fine.setdefault(k, build_costmap(p, cfg.costmap, cfg.costmap_config))
                T = run.poses[k]
                pts = candidate_points(index, seq.camera, T, cfg.border_range + 2.0)
                o = (objective(pts, T[None], seq.camera, fine[k], T, np.ones(6), cfg, FINE_SIGMA_PX, prior_weight=0.0,
                               road=occlusion_mask(p, cfg)) + lane_term(index, T[None], seq.camera, p, cfg, 1.0))
                score += float(np.nan_to_num(o[0], posinf=100.0))
            e = pose_error(seq.T_world_vehicle, run.poses)
            print(f"seed {seed} shift {dx:+.0f} m: start lon {e.lon[0]:+.2f} m; fit {score:.0f}; MAE lat after 10 s "
                  f"{np.abs(e.lat[t >= 10]).mean():.3f} m", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=("start", "check", "lon-hypotheses"))
    ap.add_argument("--drive", required=True, type=Path)
    ap.add_argument("--lane-weight", type=float, default=1.0)
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--first-seed", type=int, default=0, help="check: the seeds are FIRST … FIRST + SEEDS - 1")
    ap.add_argument("--frames", type=int, default=15, help="start: frames of the drive used")
    ap.add_argument("--ratio", type=float, default=None, help="check: how much better a pose aside must fit")
    ap.add_argument("--race-margin", type=float, default=None)
    ap.add_argument("--race-s", type=float, default=None)
    ap.add_argument("--trace", action="store_true", help="check --jump: |lat| of the 40 frames from the jump on")
    ap.add_argument("--jump", type=lambda s: [float(v) for v in s.split(",")], default=None)
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--init-sigma", nargs=2, type=float, default=None)
    ap.add_argument("--no-check", action="store_true", help="check: no lane checks (the start's search only)")
    ap.add_argument("--no-align", action="store_true", help="check: the pose graph starts at the prior itself")
    ap.add_argument("--start-shifts", default=None,
                    help="check: the start hypotheses along the road, e.g. -4,-2,0,2,4, or none (default: localize's)")
    ap.add_argument("--start-lateral", default=None,
                    help="check: the start hypotheses across the road, e.g. -3.5,3.5, or none (default: localize's)")
    ap.add_argument("--frames-of-check", type=int, default=None, help="check: only the first N frames of the drive")
    ap.add_argument("--shifts", type=lambda v: [float(x) for x in v.split(",")], default=[-4.0, -2.0, 0.0, 2.0, 4.0])
    args = ap.parse_args()
    args.seeds = args.seeds or {"start": 20, "check": 1}.get(args.what, 4)
    seq = read_lyft_sequence(args.drive)
    hd, _ = read_map(seq.map_path, None, seq.map_origin)
    index = MapIndex(hd)
    {"start": start, "check": check, "lon-hypotheses": lon_hypotheses}[args.what](args, seq, hd, index)


if __name__ == "__main__":
    main()
