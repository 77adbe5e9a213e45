"""Back-end speed on a simulated drive with oracle perception, one core.

Runs the default localizer over the drive (after one warm-up pass) ``--runs`` times for each
window N in 5 / 10 / 20 and prints the median time per step, its steps/s, and where a step's
time goes (``Localizer.timings``: road plane, map query, occlusion filter, cost map, lights,
smoother update, covariance and cost; "other" is the rest: the odometry prediction, building
the factors). Then how the map query grows with the map's size.

Targets (issue "a back end at camera rate"): whole step >= 200 steps/s at window 10 and
>= 100 at window 20, one core, median of the runs, on a quiet machine.

Usage: python benchmarks/bench_backend.py [--frames 150] [--seed 1] [--runs 3] [--json]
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

from sparseloc.backend.localizer import Localizer, LocalizerConfig  # noqa: E402
from sparseloc.datasets import read_lyft_sequence, sequence_odometry, step_sigmas  # noqa: E402
from sparseloc.maps import MapIndex, read_lanelet2  # noqa: E402
from sparseloc.sim.city import CityConfig, generate_city  # noqa: E402
from sparseloc.sim.oracle import OraclePerception  # noqa: E402
from sparseloc.sim.pipeline import simulate_drive_dataset  # noqa: E402

WINDOWS = (5, 10, 20)
TARGETS = {10: 200.0, 20: 100.0}   # steps/s


def run_window(seq, hd, index, per, window: int) -> tuple[float, dict[str, float]]:
    """Seconds per step over the frames, and the per-stage seconds per step."""
    loc = Localizer(hd, seq.camera, LocalizerConfig(window=window), index)
    loc.timings = {}
    odo, model, _ = sequence_odometry(seq)
    sig = step_sigmas(odo, model)
    loc.initialize(seq.timestamps[0], seq.T_world_vehicle[0])
    t0 = time.perf_counter()
    for k in range(len(per)):
        loc.step(seq.timestamps[k], per[k], odo.deltas[k - 1] if k else None, sig[k - 1] if k else None)
    total = (time.perf_counter() - t0) / len(per)
    stages = {name: t / len(per) for name, t in loc.timings.items()}
    stages["other"] = total - sum(stages.values())
    return total, stages


def map_query_scaling(camera) -> list[dict]:
    from sparseloc.geometry import pose

    rows = []
    for blocks in (3, 6, 10):
        w = generate_city(0, CityConfig(blocks_x=blocks, blocks_y=blocks))
        idx = MapIndex(w.map)
        P = np.array([ls.points[len(ls.points) // 2] for ls in w.map.lane_borders])
        rng = np.random.default_rng(0)
        poses = [pose(p[0], p[1], p[2], yaw=float(rng.uniform(-3, 3))).matrix() for p in P[:200]]
        t = time.perf_counter()
        for T in poses:
            idx.visible(T, camera, 80.0)
        dt = (time.perf_counter() - t) / len(poses)
        rows.append({"blocks": blocks, "border_km": sum(w.map.lane_border_length_by_kind().values()) / 1000,
                     "points": len(idx), "ms_per_query": dt * 1e3})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--runs", type=int, default=3, help="runs per window; the median is reported")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = ap.parse_args()
    say = (lambda *a, **k: None) if args.json else print
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "drive")
        say("simulating a short drive ...", flush=True)
        simulate_drive_dataset(out, seed=args.seed, length_km=max(0.2, args.frames * 1.6 / 1000),
                               city=CityConfig(blocks_x=3, blocks_y=3), progress=False)
        seq = read_lyft_sequence(out)
        hd = read_lanelet2(seq.map_path, seq.map_origin)
        index = MapIndex(hd)
        orc = OraclePerception(seq, index)
        n = min(args.frames, len(seq))
        per = [orc(k, seq.images[k]) for k in range(n)]

    run_window(seq, hd, index, per, 10)   # warm-up: compiled kernels loaded, caches filled
    result = {"frames": n, "image": f"{seq.camera.width}x{seq.camera.height}", "runs": args.runs, "windows": {}}
    say(f"\n{n} frames of {result['image']}, oracle perception, one core, median of {args.runs} runs")
    for N in WINDOWS:
        runs = [run_window(seq, hd, index, per, N) for _ in range(args.runs)]
        i = int(np.argsort([r[0] for r in runs])[len(runs) // 2])   # the median run
        total, stages = runs[i]
        result["windows"][N] = {"ms_per_step": total * 1e3, "steps_per_s": 1.0 / total,
                                "all_runs_ms": [r[0] * 1e3 for r in runs],
                                "stages_ms": {k: v * 1e3 for k, v in stages.items()}}
        say(f"  window {N:>2}: {total * 1e3:6.2f} ms/step = {1 / total:6.1f} steps/s   "
            f"(runs: {', '.join(f'{r[0] * 1e3:.2f}' for r in runs)} ms)")
        for name, v in stages.items():
            say(f"      {name:<22} {v * 1e3:6.2f} ms")
    result["targets"] = {}
    for N, target in TARGETS.items():
        got = result["windows"][N]["steps_per_s"]
        result["targets"][f"window {N} >= {target:.0f} steps/s"] = got >= target
        say(f"target >= {target:.0f} steps/s at window {N}: {'met' if got >= target else 'MISSED'} ({got:.1f})")

    result["map_query_vs_map_size"] = map_query_scaling(seq.camera)
    say("\nmap query vs map size (grid cities):")
    for r in result["map_query_vs_map_size"]:
        say(f"  {r['blocks']}x{r['blocks']} blocks, {r['border_km']:6.1f} km of borders, {r['points']:7d} points: "
            f"{r['ms_per_query']:.3f} ms/query")
    if args.json:
        print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
