"""Why single images fail with the global search: for each failed Table I trial (oracle
perception, road plane on, ±1 m/±7.5°), is the true pose's basin better by the search's own
objective (the search missed it) or worse (the objective prefers the wrong pose)?

Usage: python docs/scripts/single_frame_failures.py --drive DIR [--trials 100] [--prior-weight 1]

"The true pose's basin": the local solver from the true pose (same prior, road plane). Both
poses are compared by ``sparseloc.backend.search.objective`` on the fine cost map, as the
search compares its candidates. Prints each failure and the counts. docs/backend.md quotes it.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from sparseloc.backend.localizer import LocalizerConfig, localize_single_frame  # noqa: E402
from sparseloc.backend.search import FINE_SIGMA_PX, SearchConfig, candidate_points, global_search, objective  # noqa: E402
from sparseloc.costmap import build_costmap  # noqa: E402
from sparseloc.datasets import read_lyft_sequence  # noqa: E402
from sparseloc.experiments.single_frame import perturbations, prior_sigma_for  # noqa: E402
from sparseloc.geometry import pose_error  # noqa: E402
from sparseloc.maps import MapIndex, read_map  # noqa: E402
from sparseloc.sim.oracle import OraclePerception  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drive", required=True, type=Path)
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--prior-weight", type=float, default=1.0, help="global_search's prior_weight")
    args = ap.parse_args()
    seq = read_lyft_sequence(args.drive)
    hd, _ = read_map(seq.map_path, None, seq.map_origin)
    index = MapIndex(hd)
    orc = OraclePerception(seq, index, seed=0)
    ks = sorted(set(np.linspace(0, len(seq) - 1, args.trials).round().astype(int).tolist()))
    frames = [(seq.T_world_vehicle[k], orc(k, seq.images[k])) for k in ks]
    cfg = LocalizerConfig()
    starts, prior = perturbations(args.trials, 1.0, 7.5, 0), prior_sigma_for(1.0, 7.5)
    counts = {"right": 0, "search missed the true basin": 0, "objective prefers the wrong pose": 0}
    for i in range(args.trials):
        T_gt, per = frames[i % len(frames)]
        T0 = T_gt @ starts[i]
        res = global_search(index, seq.camera, per, T0, prior, cfg, ground=True, prior_weight=args.prior_weight)
        e = pose_error(T_gt, res.T_world_vehicle)
        if abs(e.lat) < 0.5 and abs(np.degrees(e.yaw)) < 2.5:
            counts["right"] += 1
            continue
        T_true, _, _ = localize_single_frame(index, seq.camera, per, T_gt, cfg, prior_sigma=prior, ground=True)
        fine = build_costmap(per, cfg.costmap, cfg.costmap_config)
        pts = candidate_points(index, seq.camera, T0, cfg.border_range + 4.5, SearchConfig().max_points)
        c_true, c_found = objective(pts, np.stack([T_true, res.T_world_vehicle]), seq.camera, fine, T0, prior, cfg,
                                    FINE_SIGMA_PX)
        kind = "search missed the true basin" if c_true < c_found else "objective prefers the wrong pose"
        counts[kind] += 1
        e0, et = pose_error(T_gt, T0), pose_error(T_gt, T_true)
        print(f"trial {i}: {kind}; start lat {e0.lat:+.2f} lon {e0.lon:+.2f} m yaw {np.degrees(e0.yaw):+.1f}°, "
              f"found lat {e.lat:+.2f} lon {e.lon:+.2f} m yaw {np.degrees(e.yaw):+.1f}°, true basin lat "
              f"{et.lat:+.2f} m yaw {np.degrees(et.yaw):+.1f}°; objective {c_true:.1f} (true) vs {c_found:.1f}",
              flush=True)
    print(counts)


if __name__ == "__main__":
    main()
