"""The measurements of docs/trust.md, one subcommand each (run from the repository root).

  python docs/scripts/trust_experiments.py light-gate d77          # one light moved 5 m, gate on/off, oracle
  python docs/scripts/trust_experiments.py on-road d77 d78/map.osm # share of the drive's poses on the map's roads
  python docs/scripts/trust_experiments.py network-gate d11        # the gate with the shipped network, D+ and D

Drives: `sparseloc simulate drive --seed S --length-km L --out dS` (77: 1.0 km, 78: 0.2 km,
11 and 12: 1.2 km).
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

from sparseloc.backend.localizer import LocalizerConfig
from sparseloc.datasets import read_lyft_sequence
from sparseloc.maps import MapIndex, TrafficLight, read_map
from sparseloc.perception import DEFAULT_CHECKPOINT
from sparseloc.run import NetworkPerception, localize_sequence, localize_sequence_multi
from sparseloc.sim.oracle import OraclePerception
from sparseloc.threads import set_threads


def moved_light_map(hd, index, seq, metres: float):
    """The map with the light the drive sees most moved ``metres`` sideways (not in the images)."""
    seen: dict[int, int] = {}
    for k in range(len(seq)):
        for t in index.visible(seq.T_world_vehicle[k], seq.camera, 60.0).lights:
            seen[t.id] = seen.get(t.id, 0) + 1
    lid = max(seen, key=seen.get)
    t = hd.traffic_lights[lid]
    moved = dataclasses.replace(hd)
    moved.traffic_lights = dict(hd.traffic_lights)
    shift = np.array([-t.facing[1], t.facing[0], 0.0]) * metres
    moved.traffic_lights[lid] = TrafficLight(t.id, t.points + shift, t.height, t.facing, t.subtype)
    return moved


def light_gate(drive: str) -> None:
    seq = read_lyft_sequence(drive)
    hd, _ = read_map(seq.map_path, None, seq.map_origin)
    maps = {"clean": hd, "one light moved 5 m": moved_light_map(hd, MapIndex(hd), seq, 5.0)}
    print("| map | gate | MAE lat m | MAE lon m | max |lat| m | lights used | refused |")
    for name, m in maps.items():
        for gate in (None, 13.8):
            r = localize_sequence(seq, m, OraclePerception(seq, MapIndex(m)), LocalizerConfig(light_gate_chi2=gate),
                                  progress=False)
            print(f"| {name} | {'on' if gate else 'off'} | {r.metrics['mae']['lat']:.3f} | {r.metrics['mae']['lon']:.3f} "
                  f"| {r.metrics['max_lat']:.2f} | {int(r.lights.sum())} | {r.rejected_lights} |")


def on_road(drive: str, map_path: str) -> None:
    seq = read_lyft_sequence(drive)
    hd, _ = read_map(map_path, None, seq.map_origin)
    index = MapIndex(hd)
    T = seq.T_world_vehicle
    d = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(T[:, :2, 3], axis=0), axis=1))])
    on = np.array([index.on_road(t) for t in T])
    print(json.dumps({"whole drive": float(on.mean()), "first 30 m": float(on[d < 30].mean()),
                      "first 60 m": float(on[d < 60].mean()),
                      "border points seen from the first pose": len(index.visible(T[0], seq.camera, 45.0).points)}))


def network_gate(drive: str) -> None:
    seq = read_lyft_sequence(drive)
    hd, _ = read_map(seq.map_path, None, seq.map_origin)
    per = NetworkPerception(DEFAULT_CHECKPOINT, camera_hw=(seq.camera.height, seq.camera.width))
    cfgs = {f"{c} {g}": LocalizerConfig(costmap=c, light_gate_chi2=13.8 if g == "gate" else None)
            for c in ("d+", "d") for g in ("nogate", "gate")}
    res = localize_sequence_multi(seq, hd, per, cfgs, progress=False)
    print(json.dumps({n: {"mae": r.metrics["mae"], "max_lat": r.metrics["max_lat"], "rejected": r.rejected_lights,
                          "lights": int(r.lights.sum())} for n, r in res.items()}, indent=1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("light-gate").add_argument("drive")
    p = sub.add_parser("on-road")
    p.add_argument("drive")
    p.add_argument("map")
    sub.add_parser("network-gate").add_argument("drive")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    set_threads(args.threads)
    if args.cmd == "light-gate":
        light_gate(args.drive)
    elif args.cmd == "on-road":
        on_road(args.drive, args.map)
    else:
        network_gate(args.drive)


if __name__ == "__main__":
    main()
