"""Table I's protocol (the local solver, lane borders only) on a tuning drive with the shipped
network, for D and for D+ at several ``CostMapConfig.ridge_width`` values, from the same starts.

Usage: python docs/scripts/single_frame_widths.py --drive DIR --cache DIR [--widths 0,16,48]
       [--trials 200] [--method local|search]

The network's outputs are computed once per drive and kept in ``--cache`` (see
``backend_equivalence.py``). Prints one line per (noise, cost map): success rate ± its standard
error, mean |lat| m and |yaw| ° of the successes. docs/backend.md quotes its output.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).parent))

import numpy as np  # noqa: E402

from backend_equivalence import CachedPerception  # noqa: E402
from sparseloc.backend.localizer import LocalizerConfig  # noqa: E402
from sparseloc.costmap import CostMapConfig  # noqa: E402
from sparseloc.datasets import read_lyft_sequence  # noqa: E402
from sparseloc.experiments.single_frame import single_frame_trials  # noqa: E402
from sparseloc.maps import MapIndex, read_map  # noqa: E402

NOISE = [(0.5, 2.5), (0.75, 5.0), (1.0, 7.5)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drive", required=True, type=Path)
    ap.add_argument("--cache", required=True, type=Path, help="folder of cached network outputs")
    ap.add_argument("--widths", default="0,48", help="comma-separated ridge widths for D+ (px)")
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--method", choices=("local", "search"), default="local")
    args = ap.parse_args()
    seq = read_lyft_sequence(args.drive)
    hd, _ = read_map(seq.map_path, None, seq.map_origin)
    index = MapIndex(hd)
    per = CachedPerception(seq, args.cache / args.drive.name)
    ks = sorted(set(np.linspace(0, len(seq) - 1, 200).round().astype(int).tolist()))
    frames = [(seq.T_world_vehicle[k], per(k, None)) for k in ks]
    cfgs = {"D": LocalizerConfig(costmap="d")}
    for w in (float(v) for v in args.widths.split(",")):
        cfgs[f"D+ ridge_width={w:g}"] = LocalizerConfig(costmap="d+", costmap_config=CostMapConfig(ridge_width=w))
    for r, (nm, nd) in enumerate(NOISE):
        for name, cfg in cfgs.items():
            row = single_frame_trials(frames, index, seq.camera, cfg, nm, nd, args.trials, seed=r,
                                      method=args.method, ground=args.method == "search")
            sr = row.success_rate
            se = np.sqrt(sr * (1 - sr) / args.trials)
            print(f"{args.drive.name} ±{nm} m/±{nd}° {name}: {100 * sr:.1f} ± {100 * se:.1f} % "
                  f"(lat {row.lat:.3f} m, yaw {row.yaw:.2f}°)", flush=True)


if __name__ == "__main__":
    main()
