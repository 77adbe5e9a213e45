"""The odometry scale's prior against the tyre-radius error (docs/backend.md, "The odometry scale's
prior").

Usage: python docs/scripts/scale_prior.py --drives DIR ... --cache DIR [--priors 0.02 0.01]
           [--odometry-factor 1.0] [--costmap d+]

The default pose graph with each ``scale_prior_sigma`` of ``--priors`` over each drive, the
shipped network's cached outputs (``backend_equivalence.py``'s ``CachedPerception``), seed 0.
``--odometry-factor F`` multiplies every measured odometry step's translation by F before the
run: the simulator's wheel odometry reads 1.5 % fast (true scale 1/1.015), so F = 1.015 makes
that about 3 % and F = 1/1.015 about 0. Prints MAE lon / lat / yaw, max |lat| and the scale
estimate at the end of the drive.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from backend_equivalence import CachedPerception  # noqa: E402

import sparseloc.run as run  # noqa: E402
from sparseloc.backend.localizer import LocalizerConfig  # noqa: E402
from sparseloc.datasets import read_lyft_sequence  # noqa: E402
from sparseloc.evaluation.metrics import errors_along  # noqa: E402
from sparseloc.maps import MapIndex, read_map  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drives", nargs="+", type=Path, required=True)
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("--priors", nargs="+", type=float, default=[0.02, 0.01])
    ap.add_argument("--odometry-factor", type=float, default=1.0)
    ap.add_argument("--costmap", choices=("d+", "d"), default="d+")
    args = ap.parse_args()
    measured = run.sequence_odometry

    def scaled(seq, seed):
        odo, model, emulated = measured(seq, seed)
        deltas = odo.deltas.copy()
        deltas[:, :3, 3] *= args.odometry_factor
        return dataclasses.replace(odo, deltas=deltas), model, emulated

    run.sequence_odometry = scaled
    configs = {f"{s:g}": LocalizerConfig.default(costmap=args.costmap, scale_prior_sigma=s) for s in args.priors}
    for drive in args.drives:
        seq = read_lyft_sequence(drive)
        hd, _ = read_map(seq.map_path, None, seq.map_origin)
        index = MapIndex(hd)
        res = run.localize_sequence_multi(seq, hd, CachedPerception(seq, args.cache / drive.name), configs,
                                          seed=0, index=index, progress=False)
        for name, r in res.items():
            E = errors_along(seq.T_world_vehicle, r.poses)
            print(f"{drive.name} odometry x{args.odometry_factor:g} {args.costmap.upper()} prior {name}: MAE lon "
                  f"{np.mean(np.abs(E.lon)):.3f} m, lat {np.mean(np.abs(E.lat)):.3f} m, yaw "
                  f"{np.degrees(np.mean(np.abs(E.yaw))):.3f}°, max |lat| {np.abs(E.lat).max():.2f} m, "
                  f"scale at the end {r.odometry_scale[-1]:.4f}", flush=True)


if __name__ == "__main__":
    main()
