"""Does a changed back end give the same trajectories? MAE per axis on the tuning drives.

Runs the default pose graph with D+ and D on each drive, once with the shipped network's
perception and once with the oracle, and writes the MAE (lon, lat, z, yaw, pitch, roll) of each.
The network's outputs are computed once per drive and kept in ``--cache`` (float16 on disk), so
two versions of the back end see exactly the same perception: run this with one version and
``--out ref.json``, then with the other and ``--compare ref.json`` (prints each MAE's relative
change; exits 1 when any is above ``--tolerance``). Run the reference version by putting its
``src`` first on ``PYTHONPATH``.

    python docs/scripts/backend_equivalence.py --drives /work/data/d11 /work/data/d12 \
        --cache /tmp/percache --out new.json [--compare ref.json] [--checkpoint C]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from sparseloc.backend.localizer import LocalizerConfig
from sparseloc.datasets import read_lyft_sequence
from sparseloc.maps import MapIndex, read_map
from sparseloc.observation import Detections, PerceptionOutput
from sparseloc.run import localize_sequence_multi, oracle_index
from sparseloc.sim.oracle import OraclePerception

AXES = ("lon", "lat", "z", "yaw", "pitch", "roll")   # m, deg
DET_FIELDS = ("boxes", "var_aleatoric", "var_epistemic", "scores")


class CachedPerception:
    """A network's outputs of one drive (the shipped one's, or ``checkpoint``'s), computed on
    first use and kept as float16 arrays (probabilities and uncertainty, (N,4,H,W)) and a JSON
    file of the detections. A cache is one network's: give each checkpoint its own directory."""

    def __init__(self, seq, cache: Path, checkpoint: Path | None = None):
        cache.mkdir(parents=True, exist_ok=True)
        maps, dets = cache / "maps.npy", cache / "detections.json"
        if not dets.is_file():
            self._fill(seq, maps, dets, checkpoint)
        self.maps = np.load(maps, mmap_mode="r")
        self.dets = json.loads(dets.read_text())

    @staticmethod
    def _fill(seq, maps: Path, dets: Path, checkpoint: Path | None) -> None:
        from tqdm import tqdm

        from sparseloc.perception import DEFAULT_CHECKPOINT
        from sparseloc.perception.inference import Perception

        net = Perception.from_checkpoint(checkpoint or DEFAULT_CHECKPOINT)
        h, w = seq.camera.height, seq.camera.width
        arr = np.lib.format.open_memmap(maps.with_suffix(".part.npy"), "w+", np.float16, (len(seq), 4, h, w))
        out = []
        for k in tqdm(range(len(seq)), desc=f"perceiving {seq.root}", unit="frame"):
            p = net.predict([seq.images[k]], expected_hw=(h, w))[0]
            arr[k, :3], arr[k, 3] = p.probs, p.uncertainty
            out.append({f: getattr(p.detections, f).tolist() for f in DET_FIELDS})
        arr.flush()
        del arr
        maps.with_suffix(".part.npy").rename(maps)
        dets.write_text(json.dumps(out))

    def __call__(self, k: int, image_path) -> PerceptionOutput:
        m = np.asarray(self.maps[k], dtype=np.float32)
        d = self.dets[k]
        return PerceptionOutput(m[:3], m[3], Detections(**{f: np.asarray(d[f], float).reshape(-1, 4)
                                                           if f != "scores" else np.asarray(d[f], float)
                                                           for f in DET_FIELDS}))


def changed(obj, changes: dict):
    """A frozen dataclass with ``changes`` applied; a dict value sets fields of a nested one."""
    return dataclasses.replace(obj, **{k: changed(getattr(obj, k), v) if isinstance(v, dict) else v
                                       for k, v in changes.items()})


def drive_mae(drive: Path, cache: Path, changes: dict, seed: int = 0, checkpoint: Path | None = None) -> dict:
    seq = read_lyft_sequence(drive)
    hd, _ = read_map(seq.map_path, None, seq.map_origin)
    index = MapIndex(hd)
    configs = {"d+": changed(LocalizerConfig.default(), changes),
               "d": changed(LocalizerConfig.default(costmap="d"), changes)}
    out = {}
    for source in ("network", "oracle"):
        per = (CachedPerception(seq, cache / drive.name, checkpoint) if source == "network"
               else OraclePerception(seq, oracle_index(seq, index), seed=0))
        t = time.perf_counter()
        res = localize_sequence_multi(seq, hd, per, configs, seed=seed, index=index)
        dt = time.perf_counter() - t
        for name, r in res.items():
            m = r.metrics
            out[f"{source} {name.upper()}"] = {a: float(m["mae"][a]) for a in AXES}
        print(f"{drive.name} {source}: {dt:.1f} s for {len(seq)} frames and {len(configs)} back ends", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drives", nargs="+", type=Path, required=True)
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--compare", type=Path)
    ap.add_argument("--tolerance", type=float, default=0.02, help="largest relative MAE change (default 2 %%)")
    ap.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="LocalizerConfig fields to change (VALUE as JSON; an object sets fields of a nested "
                         "config), e.g. relinearize_threshold=0.01 or 'costmap_config={\"ridge_width\": 16}'")
    ap.add_argument("--seed", type=int, default=0, help="seed of the initial-pose noise (default 0)")
    ap.add_argument("--checkpoint", type=Path, default=None,
                    help="the network whose outputs fill an empty --cache (default: the shipped cpu.pt)")
    args = ap.parse_args()
    changes = {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.set)}
    res = {d.name: drive_mae(d, args.cache, changes, args.seed, args.checkpoint) for d in args.drives}
    args.out.write_text(json.dumps(res, indent=2))
    if args.compare is None:
        return
    ref = json.loads(args.compare.read_text())
    worst = 0.0
    for drive, rows in res.items():
        for row, mae in rows.items():
            r = ref[drive][row]
            rel = {a: (mae[a] - r[a]) / r[a] for a in AXES}
            worst = max(worst, *map(abs, rel.values()))
            print(f"{drive} {row:<12} " + "  ".join(f"{a} {r[a]:.4f}->{mae[a]:.4f} ({100 * rel[a]:+.1f}%)"
                                                     for a in AXES))
    print(f"largest relative change {100 * worst:.2f} % (tolerance {100 * args.tolerance:.1f} %)")
    sys.exit(0 if worst <= args.tolerance else 1)


if __name__ == "__main__":
    main()
