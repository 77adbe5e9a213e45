"""MapIndex.visible on a city-sized grid map: time per query on one core.

Target (foundation issue): <= 1 ms per call for a city-sized map.
Usage: python benchmarks/bench_map_index.py [--size-km 3] [--block-m 100] [--queries 2000]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from sparseloc.geometry import PinholeCamera, pose  # noqa: E402
from sparseloc.maps import GeoOrigin, HdMap, Lanelet, LineString, MapIndex, TrafficLight  # noqa: E402


def grid_city(size_m: float, block_m: float) -> HdMap:
    """Streets every ``block_m`` in x and y, two lanes each way: curbs, dashed and double lines."""
    lines, lanelets, lights = {}, {}, {}
    nid = [1]

    def new_id():
        nid[0] += 1
        return nid[0]

    coords = np.arange(0.0, size_m + 1e-9, block_m)
    s = np.arange(0.0, size_m + 1e-9, 5.0)
    for axis in (0, 1):
        for c in coords:
            ids = []
            for off, typ, sub in ((-7.0, "curbstone", "high"), (-3.5, "line_thin", "dashed"),
                                  (0.0, "line_thin", "solid_solid"), (3.5, "line_thin", "dashed"),
                                  (7.0, "curbstone", "high")):
                P = np.zeros((len(s), 3))
                P[:, axis] = s
                P[:, 1 - axis] = c + off
                i = new_id()
                lines[i] = LineString(i, P, typ, sub)
                ids.append(i)
            for a, b in zip(ids[:-1], ids[1:]):
                j = new_id()
                lanelets[j] = Lanelet(j, left=b, right=a)
            for x in coords:
                k = new_id()
                ctr = np.zeros(3)
                ctr[axis] = x - 10.0
                ctr[1 - axis] = c - 8.0
                ctr[2] = 5.0
                f = np.zeros(2)
                f[axis] = -1.0
                lights[k] = TrafficLight.from_box(k, ctr, 0.35, 1.0, f)
    return HdMap(GeoOrigin(49.0, 8.4), lines, lanelets, lights)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size-km", type=float, default=3.0)
    ap.add_argument("--block-m", type=float, default=100.0)
    ap.add_argument("--queries", type=int, default=2000)
    ap.add_argument("--range", type=float, default=50.0)
    args = ap.parse_args()

    t0 = time.perf_counter()
    hd = grid_city(args.size_km * 1000, args.block_m)
    t1 = time.perf_counter()
    index = MapIndex(hd, spacing=0.5)
    t2 = time.perf_counter()
    km = sum(hd.lane_border_length_by_kind().values()) / 1000
    print(f"map: {args.size_km:.1f} km x {args.size_km:.1f} km grid, {km:.0f} km of lane borders, "
          f"{len(index):,} border points, {len(hd.traffic_lights):,} lights")
    print(f"build: map {t1 - t0:.2f} s, index {t2 - t1:.2f} s")

    cam = PinholeCamera.from_fov(640, 360, 70.0)
    rng = np.random.default_rng(0)
    size = args.size_km * 1000
    poses = []
    for _ in range(args.queries):  # on a street, heading along it
        axis = rng.integers(2)
        c = rng.choice(np.arange(0, size + 1e-9, args.block_m)) - 1.75
        s = rng.uniform(0, size)
        xy = (s, c) if axis == 0 else (c, s)
        poses.append(pose(xy[0], xy[1], 0.0, yaw=0.0 if axis == 0 else np.pi / 2))
    for T in poses[:50]:
        index.visible(T, cam, args.range)  # warm-up
    n_pts = n_lights = 0
    t = time.perf_counter()
    for T in poses:
        v = index.visible(T, cam, args.range)
        n_pts += len(v.points)
        n_lights += len(v.lights)
    dt = (time.perf_counter() - t) / len(poses)
    print(f"visible(range {args.range:.0f} m): {dt * 1e3:.3f} ms per call "
          f"(mean {n_pts / len(poses):.0f} border points, {n_lights / len(poses):.1f} lights in view)"
          f"  target <= 1 ms: {'OK' if dt <= 1e-3 else 'MISSED'}")


if __name__ == "__main__":
    main()
