"""Where the method breaks: the default pose graph (D+ and D) on one drive under each harder
world of :data:`~sparseloc.sim.conditions.ROBUSTNESS_CONDITIONS`, with the shipped network and
with the oracle (``sparseloc robustness``).

Every condition drives the same city and route (one seed), so each row differs from ``clean``
by its condition only. Per row and back end: MAE lat / lon / yaw, the largest |lat|, whether
the lane was kept (max |lat| < :data:`LANE_KEPT_M`), and for a fault with an onset (a map fault
the car comes upon, the wheel-slip burst) the frames until it recovered (:func:`recovery_frames`).
Results go to ``OUT/robustness.json``, ``OUT/robustness.md`` and ``OUT/robustness.png``, each
run's trajectory and metrics to ``OUT/runs/<row>/<source>-<dplus|d>/``; each drive and each run
is reused by a rerun while its inputs are unchanged (``OUT/cache.json``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..backend.localizer import LocalizerConfig
from ..datasets import read_lyft_sequence
from ..errors import InputError
from ..geometry import pose_error
from ..maps import MapIndex, read_map
from ..perception import DEFAULT_CHECKPOINT
from ..run import NetworkPerception, localize_sequence_multi, oracle_index, write_results
from ..sim.conditions import LIGHT_FAULT_RANGE, ROBUSTNESS_CONDITIONS, parse_conditions
from ..sim.oracle import OraclePerception
from ..sim.pipeline import simulate_drive_dataset
from .reproduce import Stages, StageCache, code_digest, file_digest

LANE_KEPT_M = 1.0            # m: max |lat| below this = the lane was kept
RECOVERED_LAT_M = 0.25       # m: |lat| within this ...
RECOVERED_LON_M = 0.75       # m: ... and |lon| within this count as recovered ...
RECOVERED_HOLD = 10          # ... for this many frames in a row
BORDER_SEEN_M = 45.0         # m: a border fault begins when its line comes this near in view
SOURCES = ("network", "oracle")
BACKENDS = {"D+": LocalizerConfig.default(), "D": LocalizerConfig.default(costmap="d")}


@dataclass(frozen=True)
class RobustnessConfig:
    """``seed`` and ``length_km`` of the drive every condition repeats; ``conditions``: row
    names of :data:`ROBUSTNESS_CONDITIONS`; ``checkpoint``: the network (None: the shipped one);
    ``network``: also run the network (False: the oracle only, much faster)."""

    seed: int = 31
    length_km: float = 1.0
    conditions: tuple[str, ...] = field(default_factory=lambda: tuple(ROBUSTNESS_CONDITIONS))
    checkpoint: str | None = None
    network: bool = True

    def __post_init__(self) -> None:
        unknown = [c for c in self.conditions if c not in ROBUSTNESS_CONDITIONS]
        if unknown:
            raise InputError(None, f"unknown condition row(s) {', '.join(unknown)}; choose from "
                                   f"{', '.join(ROBUSTNESS_CONDITIONS)}")
        if not self.length_km > 0:
            raise InputError(None, f"--length-km must be positive, got {self.length_km}")


def drive_command(name: str, seed: int, length_km: float) -> str:
    """The seeded command that simulates the drive of condition row ``name``."""
    specs = " ".join(f"--condition {s}" for s in ROBUSTNESS_CONDITIONS[name])
    return f"sparseloc simulate drive --out drives/{name} --seed {seed} --length-km {length_km:g} {specs}".rstrip()


def recovery_frames(lat: np.ndarray, lon: np.ndarray, onset: int | None, lat_tol: float = RECOVERED_LAT_M,
                    lon_tol: float = RECOVERED_LON_M, hold: int = RECOVERED_HOLD) -> int | None:
    """Frames from the fault's ``onset`` until the errors (N,) are back within tolerance for
    ``hold`` frames in a row: 0 when they never left it, None when they did not come back by the
    end of the drive (or there is no onset: -1)."""
    if onset is None:
        return -1
    ok = (np.abs(lat[onset:]) <= lat_tol) & (np.abs(lon[onset:]) <= lon_tol)
    if ok.all():
        return 0
    first_bad = int(np.argmin(ok))
    run = 0
    for i in range(first_bad, len(ok)):
        run = run + 1 if ok[i] else 0
        if run == hold:
            return i - hold + 1
    return None


def fault_onset(seq, manifest: dict, truth: MapIndex) -> int | None:
    """Frame at which the drive meets its condition's fault: the wheel-slip burst begins, a
    moved / missing light comes within :data:`LIGHT_FAULT_RANGE` in view, or a missing / shifted
    border within :data:`BORDER_SEEN_M` in view (the true map, the true poses). None: no fault
    with an onset (appearance, traffic, paint, weak IMU), or the car never meets it."""
    points = []
    for f in manifest.get("condition_faults", []):
        kind = f.get("kind")
        if kind == "wheel-slip":
            hit = np.flatnonzero(seq.timestamps >= f["t_start"])
            return int(hit[0]) if len(hit) else None
        if kind == "moved-light":
            points.append((np.asarray(f["from"], dtype=float)[None], LIGHT_FAULT_RANGE))
        if kind == "missing-light":
            lights = truth.map.traffic_lights
            points += [(lights[i].center[None], LIGHT_FAULT_RANGE) for i in f.get("lights", []) if i in lights]
        if kind in ("shifted-border", "missing-border"):
            ids = [f["line"]] if "line" in f else list(f.get("lines", []))
            points += [(truth.map.lines[i].points, BORDER_SEEN_M) for i in ids if i in truth.map.lines]
    if not points:
        return None
    for k in range(len(seq)):
        T = seq.T_world_vehicle[k]
        c = seq.camera.T_world_camera(T)[:2, 3]
        for P, reach in points:
            proj = seq.camera.project(P, T)
            near = np.linalg.norm(P[:, :2] - c, axis=1) <= reach
            if np.any(proj.valid & near):
                return k
    return None


def run_dir(out: Path, name: str, source: str, backend: str) -> Path:
    """``OUT/runs/<row>/<source>-<dplus|d>/``: trajectory.tum, groundtruth.tum, metrics.json, errors.png."""
    return out / "runs" / name / f"{source}-{'dplus' if backend == 'D+' else 'd'}"


def run_rows(drive: Path, source: str, checkpoint: Path, progress: bool, write_to=None) -> dict:
    """Localize the drive with both back ends from one pass of ``source``'s perception; the
    metrics of each (see the module docstring). ``write_to(backend) -> Path``: where each
    back end's trajectory and metrics are written (:func:`~sparseloc.run.write_results`)."""
    seq = read_lyft_sequence(drive)
    hd, _ = read_map(seq.map_path, None, seq.map_origin)
    index = MapIndex(hd)
    truth = oracle_index(seq, index)
    per = (NetworkPerception(checkpoint, camera_hw=(seq.camera.height, seq.camera.width)) if source == "network"
           else OraclePerception(seq, truth, seed=0))
    res = localize_sequence_multi(seq, hd, per, BACKENDS, seed=0, index=index, progress=progress)
    manifest = json.loads((drive / "sparseloc_sim.json").read_text())
    onset = fault_onset(seq, manifest, truth)
    out = {}
    for name, r in res.items():
        err = pose_error(seq.T_world_vehicle, r.poses)
        m = r.metrics
        rec = recovery_frames(err.lat, err.lon, onset)
        out[name] = {"mae_lat": m["mae"]["lat"], "mae_lon": m["mae"]["lon"], "mae_yaw_deg": m["mae"]["yaw"],
                     "max_lat": m["max_lat"], "lane_kept": bool(m["max_lat"] < LANE_KEPT_M),
                     "fault_onset_frame": onset, "recovery_frames": rec, "frames": len(seq)}
        if write_to is not None:
            write_results(write_to(name), seq, r, {"condition": drive.name, "perception": source, "costmap": name})
    return out


def robustness(out: str | Path, config: RobustnessConfig = RobustnessConfig(), progress: bool = True,
               log: Callable[[str], None] = print) -> dict:
    """Simulate (or reuse) each condition's drive, run it, and write the table; returns
    ``robustness.json``'s content."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = Path(config.checkpoint) if config.checkpoint else Path(DEFAULT_CHECKPOINT)
    if config.network and not ckpt.is_file():
        raise InputError(ckpt, "network checkpoint not found")
    sim_code = code_digest(Path(__file__).resolve().parents[1] / "sim")
    drives = Stages(StageCache(out), log, sim_code)
    runs = Stages(drives.cache, log, code_digest())
    sources = SOURCES if config.network else ("oracle",)
    rows = []
    n = len(config.conditions)
    for i, name in enumerate(config.conditions, 1):
        specs = ROBUSTNESS_CONDITIONS[name]
        drive = out / "drives" / name
        drives.run(f"drive {name}", {"seed": config.seed, "length_km": config.length_km, "conditions": list(specs)},
                   [drive / "sparseloc_sim.json"],
                   lambda: simulate_drive_dataset(drive, seed=config.seed, length_km=config.length_km,
                                                  conditions=parse_conditions(specs), overwrite=True,
                                                  progress=progress),
                   step=f"[{i}/{n}]", doing=f"simulating {name} → {drive}", what=f"drive {name}")
        row = {"condition": name, "specs": list(specs), "command": drive_command(name, config.seed, config.length_km)}
        for source in sources:
            path = out / "runs" / name / f"{source}.json"

            def compute(source=source, path=path):
                result = run_rows(drive, source, ckpt, progress,
                                  lambda be, source=source: run_dir(out, name, source, be))
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(json.dumps(result, indent=2))

            key = {"drive": name, "source": source, "seed": config.seed, "length_km": config.length_km,
                   **({"checkpoint": file_digest(ckpt)} if source == "network" else {})}
            runs.run(f"run {name} {source}", key, [path], compute, step=f"[{i}/{n}]",
                     doing=f"localizing {name} with the {source}", what=f"{name} {source}")
            row[source] = json.loads(path.read_text())
        rows.append(row)
    report = {"config": asdict(config), "lane_kept_m": LANE_KEPT_M,
              "recovered": {"lat_m": RECOVERED_LAT_M, "lon_m": RECOVERED_LON_M, "hold_frames": RECOVERED_HOLD},
              "rows": rows, "timings": {**drives.timings, **runs.timings}}
    tmp = out / ".robustness.json.tmp"
    tmp.write_text(json.dumps(report, indent=2))
    os.replace(tmp, out / "robustness.json")
    figure(rows, sources, out / "robustness.png")
    (out / "robustness.md").write_text(robustness_markdown(report, sources) + "\n")
    return report


def _recovery_text(r: int | None) -> str:
    return "—" if r == -1 else ("not by the end" if r is None else str(r))


def robustness_markdown(report: dict, sources=SOURCES) -> str:
    """The tables of ``robustness.json``: one per perception source, a row per condition."""
    cfg = report["config"]
    md = [f"Drive: seed {cfg['seed']}, {cfg['length_km']:g} km, every condition on the same route. "
          f"Lane kept: max |lat| < {report['lane_kept_m']:g} m. Recovery: frames from the fault's onset until "
          f"|lat| ≤ {report['recovered']['lat_m']:g} m and |lon| ≤ {report['recovered']['lon_m']:g} m "
          f"for {report['recovered']['hold_frames']} frames in a row (0: never left; —: no fault with an onset).", ""]
    for source in sources:
        md += [f"### {'The shipped network' if source == 'network' else 'The oracle'}", "",
               "| condition | D+ MAE lat m | lon m | yaw ° | max \\|lat\\| m | lane | recovery | "
               "D MAE lat m | lon m | yaw ° | max \\|lat\\| m | lane | recovery | drive |",
               "|---|" + "---:|" * 12 + "---|"]
        for row in report["rows"]:
            cells = []
            for be in ("D+", "D"):
                r = row[source][be]
                cells += [f"{r['mae_lat']:.3f}", f"{r['mae_lon']:.3f}", f"{r['mae_yaw_deg']:.3f}",
                          f"{r['max_lat']:.2f}", "kept" if r["lane_kept"] else "**lost**",
                          _recovery_text(r["recovery_frames"])]
            md.append(f"| {row['condition']} | " + " | ".join(cells) + f" | `{row['command']}` |")
        md.append("")
    return "\n".join(md)


def figure(rows: list[dict], sources, path: Path) -> None:
    """Max |lat| per condition, D+ and D, one panel per perception source, the lane line at 1 m."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["condition"] for r in rows]
    x = np.arange(len(names))
    fig, axes = plt.subplots(1, len(sources), figsize=(6.5 * len(sources), 3.6), squeeze=False)
    for ax, source in zip(axes[0], sources):
        for j, (be, color) in enumerate((("D+", "#d62728"), ("D", "#1f77b4"))):
            v = [r[source][be]["max_lat"] for r in rows]
            ax.bar(x + (j - 0.5) * 0.38, v, 0.38, color=color, label=be)
        ax.axhline(LANE_KEPT_M, color="k", ls="--", lw=0.8, label="lane lost above")
        ax.set_yscale("log")
        ax.set_xticks(x, names, rotation=45, ha="right", fontsize=8)
        ax.set_ylabel("max |lat| error [m]")
        ax.set_title(f"{'shipped network' if source == 'network' else 'oracle'} perception")
        ax.legend(fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
