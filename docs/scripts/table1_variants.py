"""Table I by the paper's protocol for cost-map variants on one drive, each against D over the
same starts (docs/backend.md, "D+ against D, trial by trial").

Usage: python docs/scripts/table1_variants.py --drive DIR --cache DIR [--seed 0] [--trials 200]
           [--variant NAME=FIELD:VALUE,FIELD:VALUE ...]

The shipped network's cached outputs (``backend_equivalence.py``'s ``CachedPerception``, filled
on first use) on the ``--trials`` evenly spaced frames ``reproduce`` takes; each noise level r of
Table I from the starts of seed ``--seed`` + r, as ``reproduce`` draws them (``reproduce`` uses its
drive's seed, 23). A variant is D+ with ``CostMapConfig`` fields changed (VALUE as JSON, a bare
word as a string), e.g. ``dist_conf=combine:dist_conf`` or ``cap30=cap:30``; ``d+`` (unchanged)
is always run. Prints, per variant and noise level, the success rate and D+ − D with its paired
standard error (:func:`sparseloc.experiments.single_frame.paired_differences`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from backend_equivalence import CachedPerception  # noqa: E402

from sparseloc.backend.localizer import LocalizerConfig  # noqa: E402
from sparseloc.datasets import read_lyft_sequence  # noqa: E402
from sparseloc.experiments.reproduce import ReproduceConfig  # noqa: E402
from sparseloc.experiments.single_frame import paired_differences, single_frame_trials  # noqa: E402
from sparseloc.maps import MapIndex, read_map  # noqa: E402


def parse_variant(text: str) -> tuple[str, dict]:
    name, _, fields = text.partition("=")
    changes = {}
    for item in filter(None, fields.split(",")):
        key, _, value = item.partition(":")
        try:
            changes[key] = json.loads(value)
        except json.JSONDecodeError:
            changes[key] = value
    return name, changes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drive", required=True, type=Path)
    ap.add_argument("--cache", required=True, type=Path)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--variant", nargs="*", default=[], type=parse_variant)
    args = ap.parse_args()
    seq = read_lyft_sequence(args.drive)
    hd, _ = read_map(seq.map_path, None, seq.map_origin)
    index = MapIndex(hd)
    per = CachedPerception(seq, args.cache / args.drive.name)
    keep = sorted(set(np.linspace(0, len(seq) - 1, min(args.trials, len(seq))).round().astype(int).tolist()))
    frames = [(seq.T_world_vehicle[k], per(k, None)) for k in keep]
    noise = ReproduceConfig().noise
    base = LocalizerConfig(route_bounds=False)

    def trials(config: LocalizerConfig) -> list[list[dict]]:
        logs = []
        for r, (nm, nd) in enumerate(noise):
            log: list[dict] = []
            single_frame_trials(frames, index, seq.camera, config, nm, nd, args.trials, seed=args.seed + r, log=log)
            logs.append(log)
        return logs

    d_logs = trials(dataclasses.replace(base, costmap="d"))
    rates = [100 * np.mean([t["success"] for t in log]) for log in d_logs]
    print(f"{args.drive.name} {'D':<12} " + "  ".join(f"{v:5.1f} %" for v in rates), flush=True)
    for name, changes in [("d+", {})] + args.variant:
        cfg = dataclasses.replace(base, costmap="d+", costmap_config=dataclasses.replace(base.costmap_config, **changes))
        cells = []
        for d_log, log in zip(d_logs, trials(cfg)):
            (p,) = paired_differences(d_log + log)
            cells.append(f"{100 * np.mean([t['success'] for t in log]):5.1f} % ({100 * p.diff:+.1f} ± {100 * p.se:.1f})")
        print(f"{args.drive.name} {name:<12} " + "  ".join(cells), flush=True)


if __name__ == "__main__":
    main()
