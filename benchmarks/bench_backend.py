"""Back-end speed on a simulated drive with oracle perception, one core.

Prints the time per frame of each stage (cost map, map query, road plane, traffic-light matching,
smoother update), how the smoother grows with the window N, and how the map query grows with map size.
Target (back-end issue): cost map + matching + smoother update >= 100 frames/s at window 10.

Usage: python benchmarks/bench_backend.py [--frames 150] [--seed 1]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

cv2.setNumThreads(1)

from sparseloc.backend.localizer import Localizer, LocalizerConfig  # noqa: E402
from sparseloc.costmap import CostMapConfig, build_costmap  # noqa: E402
from sparseloc.datasets import read_lyft_sequence  # noqa: E402
from sparseloc.maps import MapIndex, read_lanelet2  # noqa: E402
from sparseloc.datasets import sequence_odometry, step_sigmas  # noqa: E402
from sparseloc.sim.oracle import OraclePerception  # noqa: E402
from sparseloc.sim.city import CityConfig, generate_city  # noqa: E402
from sparseloc.sim.pipeline import simulate_drive_dataset  # noqa: E402


class Timer:
    def __init__(self):
        self.t = {}

    def add(self, name, dt):
        self.t.setdefault(name, []).append(dt)

    def ms(self, name):
        return 1e3 * float(np.mean(self.t[name])) if name in self.t else float("nan")


def run_window(seq, hd, index, per, window, timer=None):
    cfg = LocalizerConfig(window=window, costmap_config=CostMapConfig(scale=0.5))
    loc = Localizer(hd, seq.camera, cfg, index)
    odo, model, _ = sequence_odometry(seq)
    sig = step_sigmas(odo, model)
    loc.initialize(seq.timestamps[0], seq.T_world_vehicle[0])
    t0 = time.perf_counter()
    for k in range(len(per)):
        t = time.perf_counter()
        loc.step(seq.timestamps[k], per[k], odo.deltas[k - 1] if k else None, sig[k - 1] if k else None)
        if timer is not None:
            timer.add("step (all stages)", time.perf_counter() - t)
    return (time.perf_counter() - t0) / len(per)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "drive")
        print("simulating a short drive ...", flush=True)
        simulate_drive_dataset(out, seed=args.seed, length_km=max(0.2, args.frames * 1.6 / 1000),
                               city=CityConfig(blocks_x=3, blocks_y=3), progress=False)
        seq = read_lyft_sequence(out)
        hd = read_lanelet2(seq.map_path, seq.map_origin)
        index = MapIndex(hd)
        orc = OraclePerception(seq, index)
        n = min(args.frames, len(seq))
        per = [orc(k, seq.images[k]) for k in range(n)]

    timer = Timer()
    cfg = CostMapConfig(scale=0.5)
    for p in per:
        t = time.perf_counter()
        build_costmap(p, "d+", cfg)
        timer.add("cost map D+", time.perf_counter() - t)
        t = time.perf_counter()
        build_costmap(p, "d", cfg)
        timer.add("cost map D", time.perf_counter() - t)
    for k in range(n):
        t = time.perf_counter()
        index.visible(seq.T_world_vehicle[k], seq.camera, 80.0, margin=10.0)
        timer.add("map query", time.perf_counter() - t)
    gcfg = LocalizerConfig()
    for k in range(n):
        t = time.perf_counter()
        index.ground_plane(seq.T_world_vehicle[k][:2, 3], gcfg.ground_radius)
        timer.add("road plane", time.perf_counter() - t)
    from sparseloc.matching import LightMatcher

    m = LightMatcher()
    for k in range(n):
        vis = index.visible(seq.T_world_vehicle[k], seq.camera, 80.0)
        t = time.perf_counter()
        m.associate(seq.T_world_vehicle[k], seq.camera, vis.lights, per[k].detections)
        timer.add("light matching", time.perf_counter() - t)
    print(f"\n{n} frames of 640x360, oracle perception, one core")
    for name in ("cost map D+", "cost map D", "map query", "road plane", "light matching"):
        print(f"  {name:<18} {timer.ms(name):7.2f} ms/frame")
    per_frame = {}
    for N in (5, 10, 20):
        per_frame[N] = run_window(seq, hd, index, per, N, timer if N == 10 else None)
        print(f"  whole step, window {N:>2}: {per_frame[N] * 1e3:7.2f} ms/frame = {1 / per_frame[N]:6.1f} frames/s")
    smoother = (timer.ms("step (all stages)") - timer.ms("cost map D+") - timer.ms("map query")
                - timer.ms("road plane") - timer.ms("light matching"))
    print(f"  smoother update alone (window 10, derived): {smoother:.2f} ms/frame")
    fps = 1 / per_frame[10]
    print(f"target >= 100 frames/s at window 10: {'met' if fps >= 100 else 'MISSED'} ({fps:.1f})")

    print("\nmap query vs map size (grid cities):")
    for blocks in (3, 6, 10):
        w = generate_city(0, CityConfig(blocks_x=blocks, blocks_y=blocks))
        idx = MapIndex(w.map)
        P = np.array([ls.points[len(ls.points) // 2] for ls in w.map.lane_borders])
        poses = []
        from sparseloc.geometry import pose

        for p in P[:200]:
            poses.append(pose(p[0], p[1], p[2], yaw=float(np.random.default_rng(0).uniform(-3, 3))).matrix())
        t = time.perf_counter()
        for T in poses:
            idx.visible(T, seq.camera, 80.0)
        dt = (time.perf_counter() - t) / len(poses)
        km = sum(w.map.lane_border_length_by_kind().values()) / 1000
        print(f"  {blocks}x{blocks} blocks, {km:6.1f} km of borders, {len(idx):7d} points: {dt * 1e3:.3f} ms/query")


if __name__ == "__main__":
    main()
