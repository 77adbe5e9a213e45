"""Single-image localization speed, one core: the local solver alone and the global search.

Simulates a short drive (oracle perception), runs Table I trials at ±1 m / ±7.5° with the road
plane, and prints the median and 90th-percentile time per trial and the success count of each
method. Target (issue #20): a search trial takes <= 0.3 s median on one core. ``start``: the
search a GNSS-grade start runs on each of its first images (3 m / 10° prior, along the road too,
the ego-lane term at weight 1), from the same starts; no target.

Usage: python benchmarks/bench_single_frame.py [--trials 40] [--seed 1] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

cv2.setNumThreads(1)

from sparseloc.backend.localizer import LocalizerConfig, localize_single_frame  # noqa: E402
from sparseloc.backend.search import SearchConfig, global_search  # noqa: E402
from sparseloc.costmap import CostMapConfig  # noqa: E402
from sparseloc.datasets import read_lyft_sequence  # noqa: E402
from sparseloc.experiments.single_frame import (SUCCESS_LAT_M, SUCCESS_YAW_DEG, perturbations,  # noqa: E402
                                                prior_sigma_for)
from sparseloc.geometry import pose_error  # noqa: E402
from sparseloc.maps import MapIndex, read_lanelet2  # noqa: E402
from sparseloc.run import gnss_noise  # noqa: E402
from sparseloc.sim.city import CityConfig  # noqa: E402
from sparseloc.sim.oracle import OraclePerception  # noqa: E402
from sparseloc.sim.pipeline import simulate_drive_dataset  # noqa: E402

TARGET_S = 0.3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "drive")
        simulate_drive_dataset(out, seed=args.seed, length_km=0.3, city=CityConfig(blocks_x=3, blocks_y=3),
                               progress=False)
        seq = read_lyft_sequence(out)
        hd = read_lanelet2(seq.map_path, seq.map_origin)
        index = MapIndex(hd)
        orc = OraclePerception(seq, index, seed=0)
        ks = np.linspace(10, len(seq) - 10, args.trials).round().astype(int)
        per = [orc(int(k), seq.images[k]) for k in ks]
    cfg = LocalizerConfig(costmap_config=CostMapConfig(scale=0.5))
    D = perturbations(len(ks), 1.0, 7.5, seed=5)
    prior = prior_sigma_for(1.0, 7.5)
    res = {}
    methods = ("local", "search", "start")
    for name in methods:
        times, ok = [], 0
        for i, k in enumerate(ks):
            T_gt = seq.T_world_vehicle[k]
            t = time.perf_counter()
            if name == "local":
                T = localize_single_frame(index, seq.camera, per[i], T_gt @ D[i], cfg, prior_sigma=prior, ground=True)[0]
            elif name == "search":
                T = global_search(index, seq.camera, per[i], T_gt @ D[i], prior, cfg, ground=True).T_world_vehicle
            else:
                T = global_search(index, seq.camera, per[i], T_gt @ D[i], gnss_noise(3.0, 10.0), cfg,
                                  SearchConfig(lane_weight=1.0, search_lon=True), ground=True).T_world_vehicle
            times.append(time.perf_counter() - t)
            e = pose_error(T_gt, T)
            ok += bool(abs(e.lat) < SUCCESS_LAT_M and abs(np.degrees(e.yaw)) < SUCCESS_YAW_DEG)
        res[name] = {"median_s": float(np.median(times)), "p90_s": float(np.percentile(times, 90)),
                     "successes": ok, "trials": len(ks)}
    res["target_median_s"] = TARGET_S
    res["target_met"] = res["search"]["median_s"] <= TARGET_S
    if args.json:
        print(json.dumps(res))
        return
    print(f"{len(ks)} trials at ±1 m / ±7.5°, oracle perception, road plane, one core")
    for name in methods:
        r = res[name]
        print(f"  {name:<7} median {r['median_s'] * 1e3:6.0f} ms  p90 {r['p90_s'] * 1e3:6.0f} ms  "
              f"success {r['successes']}/{r['trials']}")
    print(f"target search <= {TARGET_S} s median: {'met' if res['target_met'] else 'MISSED'}")


if __name__ == "__main__":
    main()
