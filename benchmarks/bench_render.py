"""Camera renderer on a city world: top-down raster build time and memory, frames per second of
``Renderer.render`` alone and with ``encode_jpeg``, at 640x360 on one core.

Targets (renderer issue): >= 20 frames/s including JPEG on a ~600 m city; raster build for an
~800 m world <= ~10 s and <= ~0.5 GB.

The worlds come from the seeded city generator (streets with curves, intersections, lights on
poles and mast arms, parked cars, buildings, trees, hills). The camera drives along lanelet centre
lines with a few moving cars ahead and a random look per frame (day, dusk, overcast, some motion
blur).

Usage: python benchmarks/bench_render.py [--frames 150] [--seed 0] [--skip-800]
"""

from __future__ import annotations

import argparse
import os
import resource
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from sparseloc.geometry import PinholeCamera, forward_camera_extrinsic, pose  # noqa: E402
from sparseloc.sim.city import CityConfig, generate_city  # noqa: E402
from sparseloc.sim.ground import build_ground_rasters  # noqa: E402
from sparseloc.sim.shapes import (arc_length, lanelet_bounds,  # noqa: E402
                                  matched_bounds)
from sparseloc.sim.render import Appearance, Renderer, encode_jpeg  # noqa: E402
from sparseloc.sim.world import Box3d  # noqa: E402

TARGET_FPS = 20.0


def rss_mb() -> float:
    """Peak resident memory of this process so far (MB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def drive(world, n: int, rng: np.random.Generator):
    """``n`` (pose, lanelet id, movers) along the centre lines of random road lanelets."""
    hd = world.map
    lanes = [ll for ll in hd.road_lanelets
             if hd.lines[ll.left].visible or hd.lines[ll.right].visible]
    out = []
    while len(out) < n:
        ll = lanes[rng.integers(len(lanes))]
        Lb, Rb = matched_bounds(*lanelet_bounds(hd, ll), step=0.5)
        C = 0.5 * (Lb + Rb)
        s = arc_length(C)
        if s[-1] < 10:
            continue
        for s0 in np.arange(2.0, s[-1] - 2.0, 1.5)[:12]:
            i = int(np.searchsorted(s, s0))
            d = C[min(i + 2, len(C) - 1)] - C[max(i - 2, 0)]
            yaw = float(np.arctan2(d[1], d[0]))
            p = C[i]
            T = pose(p[0], p[1], float(world.terrain.height(p[0], p[1])), yaw=yaw,
                     pitch=float(rng.normal(0, 0.01)), roll=float(rng.normal(0, 0.005)))
            movers = []
            for ahead in rng.uniform(8, 40, rng.integers(0, 3)):
                q = p + ahead * d / np.linalg.norm(d)
                z = float(world.terrain.height(q[0], q[1]))
                movers.append(Box3d(np.array([q[0], q[1], z + 0.75]), np.array([4.5, 1.85, 1.5]), yaw,
                                    (int(rng.integers(20, 230)),) * 3, "car"))
            out.append((T, ll.id, movers))
    return out[:n]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-800", action="store_true", help="skip the ~800 m raster build")
    args = ap.parse_args()
    cv2.setNumThreads(1)

    world = generate_city(args.seed)
    x0, y0, x1, y1 = world.bounds
    print(f"city: {x1 - x0:.0f} m x {y1 - y0:.0f} m, {len(world.boxes)} boxes, {len(world.trees)} trees, "
          f"{len(world.map.traffic_lights)} lights, {len(world.map.road_lanelets)} road lanelets")
    cam = PinholeCamera.from_fov(640, 360, 70.0, forward_camera_extrinsic(1.6, 0.0, 1.5, np.radians(2.0)))
    rss0 = rss_mb()
    t0 = time.perf_counter()
    r = Renderer(world, cam, seed=args.seed)
    t_init = time.perf_counter() - t0
    print(f"renderer init (rasters + scene): {t_init:.2f} s, rasters {r.ground.nbytes / 2**20:.0f} MiB, "
          f"peak RSS +{rss_mb() - rss0:.0f} MB")

    rng = np.random.default_rng(args.seed)
    frames = drive(world, args.frames, rng)
    looks = [Appearance.random(rng) for _ in frames]
    for T, lid, mv in frames[:5]:                        # warm up
        r.render(T, direct_lanelets=[lid], movers=mv)
    t0 = time.perf_counter()
    for (T, lid, mv), app in zip(frames, looks):
        r.render(T, direct_lanelets=[lid], movers=mv, appearance=app)
    fps_render = len(frames) / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    n_bytes = 0
    for (T, lid, mv), app in zip(frames, looks):
        f = r.render(T, direct_lanelets=[lid], movers=mv, appearance=app)
        n_bytes += len(encode_jpeg(f.image, app.jpeg_quality))
    fps_jpeg = len(frames) / (time.perf_counter() - t0)
    print(f"render 640x360, one core: {fps_render:.1f} frames/s ({1000 / fps_render:.1f} ms/frame)")
    print(f"render + JPEG:            {fps_jpeg:.1f} frames/s ({1000 / fps_jpeg:.1f} ms/frame, "
          f"{n_bytes / len(frames) / 1024:.0f} KiB/frame)")
    verdict = "met" if fps_jpeg >= TARGET_FPS else "NOT met"
    print(f"target {TARGET_FPS:.0f} frames/s including JPEG: {verdict}")

    if not args.skip_800:
        big = generate_city(args.seed, CityConfig(blocks_x=6, blocks_y=6, block_size=(110.0, 150.0)))
        x0, y0, x1, y1 = big.bounds
        rss0 = rss_mb()
        t0 = time.perf_counter()
        g = build_ground_rasters(big, 0.1, args.seed)
        dt = time.perf_counter() - t0
        print(f"raster build, {x1 - x0:.0f} m x {y1 - y0:.0f} m world at 0.1 m/px: {dt:.1f} s, "
              f"{g.nbytes / 2**20:.0f} MiB, peak RSS +{rss_mb() - rss0:.0f} MB "
              f"(target <= ~10 s, <= ~512 MiB: {'met' if dt <= 10 and g.nbytes <= 2**29 else 'NOT met'})")


if __name__ == "__main__":
    main()
