"""Cost maps D and D+: build time and bicubic sampling time per 640×360 frame on one core.

Target (cost-map issue): build + sampling 1000 points <= 2 ms per 640×360 frame, one core.
Prints, for D and each D+ combine mode at scale 1 and 0.5 (exact distance transform) and at 0.5
with OpenCV's 5×5 chamfer distance (``precise=False``), the median and best time of the build and
of sampling, and whether median build + median sampling meets the target.
Usage: python benchmarks/bench_costmap.py [--reps 200] [--points 1000] [--width 640 --height 360]
       [--horizon 0.42]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from sparseloc.costmap import COMBINE_MODES, CostMapConfig, build_costmap  # noqa: E402
from sparseloc.observation import ALTERNATIVE, BACKGROUND, DIRECT  # noqa: E402
from sparseloc.sim.oracle import oracle_perception  # noqa: E402

TARGET_MS = 2.0


def road_label(h: int, w: int, horizon: float = 0.42) -> np.ndarray:
    """Three lanes (direct, alternative ×2) up to the horizon row ``horizon``·h, a strip cut out on
    the right."""
    lab = np.full((h, w), BACKGROUND, np.uint8)
    top = int(horizon * h)

    def quad(x0, x1, x2, x3, cls):
        pts = np.array([[x0 * w, h - 1], [x1 * w, top], [x2 * w, top], [x3 * w, h - 1]], np.int32)
        cv2.fillPoly(lab, [pts], cls)

    quad(-0.2, 0.46, 0.60, 1.25, ALTERNATIVE)
    quad(0.15, 0.49, 0.52, 0.62, DIRECT)
    quad(1.05, 0.59, 0.62, 1.4, BACKGROUND)
    return lab


def timed(fn, reps: int) -> tuple[float, float]:
    """(median, best) ms per call."""
    fn()
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return float(np.median(out)) * 1e3, float(np.min(out)) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=360)
    ap.add_argument("--horizon", type=float, default=0.42,
                    help="road up to this fraction of the height (0: borders span the frame, the "
                         "distance transform's worst case)")
    args = ap.parse_args()
    cv2.setNumThreads(1)

    w, h = args.width, args.height
    perception = oracle_perception(road_label(h, w, args.horizon), np.zeros((0, 4)), np.zeros(0),
                                   seed=0)
    rng = np.random.default_rng(0)
    uv = rng.uniform([-5.0, 0.3 * h], [w + 5.0, h + 5.0], size=(args.points, 2))

    cases = [("d", "dist")] + [("d+", c) for c in COMBINE_MODES]
    print(f"{w}x{h} (road from row {int(args.horizon * h)}), {args.points} points, one core "
          f"(cv2 threads 1), {args.reps} reps; ms as median (best)")
    print(f"{'kind':4} {'combine':15} {'scale':>5} {'dist':8} {'build':>14} {'sample':>14} "
          f"{'total':>7}  target {TARGET_MS:g} ms")
    for scale, precise in ((1.0, True), (0.5, True), (0.5, False)):
        for kind, combine in cases:
            cfg = CostMapConfig(combine=combine, scale=scale, precise=precise)
            cmap = build_costmap(perception, kind, cfg)
            b_med, b_best = timed(lambda: build_costmap(perception, kind, cfg), args.reps)
            s_med, s_best = timed(lambda: cmap.sample(uv), args.reps)
            total = b_med + s_med
            ok = "met" if total <= TARGET_MS else "MISSED"
            label = combine if kind == "d+" else "-"
            dist = "precise" if precise else "chamfer5"
            print(f"{kind:4} {label:15} {scale:5.2f} {dist:8} {b_med:7.3f} ({b_best:5.3f}) "
                  f"{s_med:7.3f} ({s_best:5.3f}) {total:7.3f}  {ok}")

if __name__ == "__main__":
    main()
