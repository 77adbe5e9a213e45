"""How well the way ahead's unpainted bounds fit each cost map at the true pose (docs/backend.md,
"The way ahead's unpainted bounds").

Usage: python docs/scripts/way_fit.py --drive DIR [--frames 200] [--checkpoint C]

On evenly spaced frames of a drive, the shipped network's (or ``--checkpoint``'s) perception: for
the frames whose true pose stands in a lanelet with a way ahead and sees at least 10 of the chosen
way's points (``backend.ways.best_way``), the mean robust cost (σ = 4 px, the single-image
stage's) of the visible painted border points and of the way's points, on D+ and on D. Prints the
frame count and the median and mean of the four.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "2")

import numpy as np  # noqa: E402

from sparseloc.backend.factors import lane_border_error  # noqa: E402
from sparseloc.backend.localizer import LocalizerConfig  # noqa: E402
from sparseloc.backend.ways import best_way, in_view  # noqa: E402
from sparseloc.costmap import build_costmap  # noqa: E402
from sparseloc.datasets import read_lyft_sequence  # noqa: E402
from sparseloc.geometry import as_pose3  # noqa: E402
from sparseloc.maps import MapIndex, read_map  # noqa: E402
from sparseloc.perception import DEFAULT_CHECKPOINT  # noqa: E402
from sparseloc.run import NetworkPerception  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drive", required=True, type=Path)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    args = ap.parse_args()
    seq = read_lyft_sequence(args.drive)
    hd, _ = read_map(seq.map_path, None, seq.map_origin)
    index = MapIndex(hd)
    net = NetworkPerception(args.checkpoint, camera_hw=(seq.camera.height, seq.camera.width))
    cfg = LocalizerConfig()
    rows = []
    for k in sorted(set(np.linspace(0, len(seq) - 1, args.frames).round().astype(int).tolist())):
        T = seq.T_world_vehicle[k]
        lane = int(index.lanelets_at(T[None])[0])
        painted = index.visible(T, seq.camera, max_range=cfg.border_range, margin=cfg.image_margin).points
        if lane < 0 or not index.ways_ahead(lane) or not len(painted):
            continue
        per = net(k, seq.images[k])
        row = []
        for kind in ("d+", "d"):
            cm = build_costmap(per, kind, cfg.costmap_config)
            way = best_way(index, seq.camera, T, painted, cm, 4.0, cfg)
            seen, _ = in_view(way, seq.camera, T, cfg)
            if seen.sum() < 10:
                break
            for pts in (painted, way[seen]):
                r, _ = lane_border_error(as_pose3(T), pts, seq.camera, cm, cm.cap, 4.0, cfg.lane_cauchy_k)
                row.append(float(np.mean(r**2)))
        if len(row) == 4:
            rows.append(row)
    R = np.array(rows).reshape(-1, 4)
    print(f"{len(R)} frames see >= 10 points of a way at the true pose")
    for name, f in (("median", np.median), ("mean", np.mean)):
        v = f(R, axis=0)
        print(f"{name} mean robust cost: D+ painted {v[0]:.3f} way {v[1]:.3f} | D painted {v[2]:.3f} way {v[3]:.3f}")


if __name__ == "__main__":
    main()
