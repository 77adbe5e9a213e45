"""Two `sparseloc localize` runs side by side: does each keep its speed?

Simulates (once, cached) a short drive, then times `sparseloc localize` with the shipped network
on it: alone, and two at once, first with `--threads N/2` each (one thread each on two cores: the
share of the machine each may use), then with no `--threads` and OMP_NUM_THREADS unset (each
process sizes its pools to every CPU it may use: the oversubscription the `--threads` option is
for). Prints wall times and the speed of each side-by-side run relative to the solo run.
Target (issue "Trust"): each of two side-by-side runs with their share of threads >= 0.4x solo.

Usage: python benchmarks/bench_parallel.py [--length-km 0.2] [--json] [--cache DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sparseloc.threads import available_cpus


def localize_cmd(drive: Path, out: Path, threads: int | None) -> list[str]:
    cmd = [sys.executable, "-m", "sparseloc", "localize", "--sequence", str(drive), "--out", str(out)]
    return cmd + (["--threads", str(threads)] if threads else [])


def timed(cmds: list[list[str]], env: dict) -> list[float]:
    """Start every command at once; wall seconds of each."""
    t0 = time.perf_counter()
    procs = [subprocess.Popen(c, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE) for c in cmds]
    ends = [0.0] * len(procs)
    pending = set(range(len(procs)))
    while pending:
        for i in list(pending):
            if procs[i].poll() is not None:
                ends[i] = time.perf_counter() - t0
                pending.discard(i)
                if procs[i].returncode != 0:
                    raise SystemExit(f"{' '.join(cmds[i])} failed:\n{procs[i].stderr.read().decode()[-2000:]}")
        time.sleep(0.05)
    return ends


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--length-km", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "sparseloc-bench-parallel")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    drive = args.cache / f"drive-{args.seed}-{args.length_km}"
    if not (drive / "sparseloc_sim.json").is_file():
        subprocess.run([sys.executable, "-m", "sparseloc", "simulate", "drive", "--out", str(drive), "--seed",
                        str(args.seed), "--length-km", str(args.length_km), "--overwrite"], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    cpus = available_cpus()
    share = max(1, cpus // 2)
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    out = args.cache / "runs"
    solo = timed([localize_cmd(drive, out / "solo", share)], env)[0]
    pair = timed([localize_cmd(drive, out / f"pair{i}", share) for i in range(2)], env)
    solo_all = timed([localize_cmd(drive, out / "solo_all", None)], env)[0]
    pair_all = timed([localize_cmd(drive, out / f"all{i}", None) for i in range(2)], env)
    res = {
        "cpus": cpus, "threads_each": share,
        "solo_s": round(solo, 2), "pair_s": [round(t, 2) for t in pair],
        "pair_speed_vs_solo": [round(solo / t, 3) for t in pair],
        "solo_all_threads_s": round(solo_all, 2), "pair_all_threads_s": [round(t, 2) for t in pair_all],
        "pair_all_threads_speed_vs_solo": [round(solo_all / t, 3) for t in pair_all],
        "target": 0.4,
    }
    if args.json:
        print(json.dumps(res))
        return
    ok = min(res["pair_speed_vs_solo"]) >= res["target"]
    print(f"{cpus} CPUs; drive {drive} ({args.length_km} km), shipped network")
    print(f"solo, --threads {share}:            {solo:7.1f} s")
    print(f"two at once, --threads {share} each: {pair[0]:7.1f} s, {pair[1]:7.1f} s  -> "
          f"{res['pair_speed_vs_solo'][0]:.2f}x and {res['pair_speed_vs_solo'][1]:.2f}x solo speed "
          f"(target >= 0.40x: {'met' if ok else 'MISSED'})")
    print(f"solo, all {cpus} threads:            {solo_all:7.1f} s")
    print(f"two at once, all threads each:    {pair_all[0]:7.1f} s, {pair_all[1]:7.1f} s  -> "
          f"{res['pair_all_threads_speed_vs_solo'][0]:.2f}x and {res['pair_all_threads_speed_vs_solo'][1]:.2f}x")


if __name__ == "__main__":
    main()
