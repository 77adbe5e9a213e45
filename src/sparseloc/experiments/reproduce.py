"""The paper's experiments in one call (``sparseloc reproduce`` / ``sparseloc demo``).

Stages, each cached under the output folder and skipped on a rerun whose inputs match
(``DIR/cache.json`` holds the key of every finished stage):

1. ``drive``: the simulated drive (Lyft format) in ``DIR/drive``;
2. ``heldout``: a perception set (BDD100K layout) from seeds and cities never used in training,
   in ``DIR/heldout``;
3. ``network``: the shipped (or given) network over every frame of the drive, feeding the D+ and
   D pose graphs in one pass (``DIR/runs/D+``, ``DIR/runs/D``) and keeping evenly spaced frames
   for Table I (``DIR/table1.json``, every trial in ``DIR/table1_trials.csv``);
4. ``oracle`` and ``odometry``: the same drive with the simulator's oracle perception, and with
   odometry alone (dead reckoning);
5. ``calibration``: ECE / ENCE / mIoU / AP50 on the held-out set, and the calibration plot;
6. figures and ``DIR/report.md`` / ``DIR/report.json`` (always rewritten).

Every run folder holds ``trajectory.tum`` and ``groundtruth.tum`` (TUM format: any outside tool,
e.g. ``evo_ape tum groundtruth.tum trajectory.tum``, recomputes Table II) and ``metrics.json``.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from .. import __version__
from ..backend.localizer import LocalizerConfig
from ..datasets import read_lyft_sequence
from ..errors import InputError
from ..evaluation import errors_along, read_tum
from ..evaluation.plots import plot_errors_along
from ..maps import MapIndex, read_lanelet2
from ..perception import DEFAULT_CHECKPOINT
from ..perception.inference import Perception
from ..perception.jobs import calibrate
from ..run import NetworkPerception, dead_reckoning, localize_sequence, localize_sequence_multi, write_results
from ..sim.oracle import OraclePerception
from ..sim.pipeline import simulate_drive_dataset, simulate_perception_dataset
from .figures import FramePanel, plot_reprojection, plot_softmax_vs_evidential
from .ablation import ablation_markdown, ablation_rows, run_of, unique_configs
from .single_frame import SUCCESS_LAT_M, SUCCESS_YAW_DEG, paired_differences, single_frame_trials

# the paper (§7), for the report.
PAPER_TABLE1 = [
    {"noise_m": 0.5, "noise_deg": 2.5, "costmap": "D", "success_rate": 0.52, "lat": 0.26, "z": 0.33, "yaw": 1.17, "pitch": 1.27, "roll": 1.19},
    {"noise_m": 0.5, "noise_deg": 2.5, "costmap": "D+", "success_rate": 0.78, "lat": 0.24, "z": 0.23, "yaw": 1.05, "pitch": 1.00, "roll": 0.97},
    {"noise_m": 0.75, "noise_deg": 5.0, "costmap": "D", "success_rate": 0.49, "lat": 0.26, "z": 0.42, "yaw": 1.21, "pitch": 1.61, "roll": 1.63},
    {"noise_m": 0.75, "noise_deg": 5.0, "costmap": "D+", "success_rate": 0.68, "lat": 0.24, "z": 0.33, "yaw": 1.04, "pitch": 1.38, "roll": 1.25},
    {"noise_m": 1.0, "noise_deg": 7.5, "costmap": "D", "success_rate": 0.45, "lat": 0.25, "z": 0.51, "yaw": 1.21, "pitch": 2.19, "roll": 2.25},
    {"noise_m": 1.0, "noise_deg": 7.5, "costmap": "D+", "success_rate": 0.57, "lat": 0.24, "z": 0.41, "yaw": 1.00, "pitch": 1.80, "roll": 1.41},
]
PAPER_TABLE2 = {"rmse": {"lon": 0.61, "lat": 0.25, "z": 0.28, "yaw": 1.30, "pitch": 0.59, "roll": 0.63},
                "mae": {"lon": 0.45, "lat": 0.19, "z": 0.17, "yaw": 1.01, "pitch": 0.45, "roll": 0.42}}
PAPER_CALIBRATION = {"ece": 0.053, "ence": 0.115}
COMPONENTS = ("lon", "lat", "z", "yaw", "pitch", "roll")
TABLE2_ROWS = ("D+", "D", "odometry", "oracle")
HELDOUT_SEED_OFFSET = 1000   # held-out perception set seed = seed + this (training used seed 0)
HELDOUT_IMAGES_PER_CITY = 50  # the held-out set comes from many cities
#: version of the perception-set generator (2: light-rich cities and frames); part of the cache key
PERCEPTION_SET_VERSION = 2


@dataclass(frozen=True)
class ReproduceConfig:
    """What :func:`reproduce` runs.

    Attributes:
        seed: seed of the drive (its city, route, odometry noise, rendering) and of the trials;
            the held-out perception set uses ``seed + 1000``. The default 23 is a drive never
            used while tuning the back end (tuning used 7 and 11) in a city not in the network's
            training set (perception seed 0).
        length_km: drive length. heldout_images: images of the held-out perception set.
        trials: single-image trials per Table I row. noise: Table I rows (± m, ± deg).
        checkpoint: network checkpoint (default: the shipped one).
        figure_frames: frames in the reprojection figure.
        ablation: also run the ablation rows (:mod:`sparseloc.experiments.ablation`) in the
            network's pass over the drive (about 7 min more on the full drive).
    """

    seed: int = 23
    length_km: float = 2.6
    heldout_images: int = 400
    trials: int = 200
    noise: tuple[tuple[float, float], ...] = ((0.5, 2.5), (0.75, 5.0), (1.0, 7.5))
    checkpoint: str | None = None
    figure_frames: int = 4
    quick: bool = False
    ablation: bool = True

    @classmethod
    def quick_run(cls, seed: int = 23, checkpoint: str | None = None) -> "ReproduceConfig":
        """The ``--quick`` settings: a 0.5 km drive, 100 held-out images, 50 trials per row."""
        return cls(seed=seed, length_km=0.5, heldout_images=100, trials=50, checkpoint=checkpoint, quick=True,
                   ablation=False)


# --------------------------------------------------------------------------- cache


class StageCache:
    """``DIR/cache.json``: stage name → key of the inputs it was computed from."""

    def __init__(self, root: Path):
        self.path = root / "cache.json"
        try:
            self.keys = json.loads(self.path.read_text()) if self.path.is_file() else {}
        except (OSError, json.JSONDecodeError):
            self.keys = {}

    def valid(self, stage: str, key: dict, *paths: Path) -> bool:
        return self.keys.get(stage) == key and all(p.exists() for p in paths)

    def done(self, stage: str, key: dict) -> None:
        self.keys[stage] = key
        tmp = self.path.with_name(".cache.json.tmp")
        tmp.write_text(json.dumps(self.keys, indent=1))
        os.replace(tmp, self.path)

    def drop(self, stage: str) -> None:
        self.keys.pop(stage, None)


def code_digest(root: Path | None = None) -> str:
    """Digest of the package's source: every ``*.py`` under ``root`` (default: the installed
    ``sparseloc`` package), by relative path and content. Part of every stage's key, so that a
    change of the code recomputes what it could change, with or without a version bump."""
    root = Path(root) if root is not None else Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        if "__pycache__" in f.parts:
            continue
        h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


class Stages:
    """Runs the stages of :func:`reproduce`: each is skipped when its key (plus the code digest)
    matches the cache and its files exist, else recomputed and marked done; its time is added
    to ``timings``."""

    def __init__(self, cache: StageCache, log: Callable[[str], None], code: str):
        self.cache, self.log, self.code = cache, log, code
        self.timings: dict[str, float] = {}

    def run(self, stage: str, key: dict, paths: list[Path], compute: Callable[[], None], *, step: str,
            doing: str, what: str, timing: str | None = None) -> bool:
        """``compute()`` unless cached; returns whether it ran. ``step`` e.g. "[3/6]"; ``doing``
        is logged before computing, "``what``: reusing" when cached."""
        t = time.time()
        key = {**key, "code": self.code}
        ran = not self.cache.valid(stage, key, *paths)
        if ran:
            self.cache.drop(stage)
            self.log(f"{step} {doing}")
            compute()
            self.cache.done(stage, key)
        else:
            self.log(f"{step} {what}: reusing")
        name = timing or stage
        self.timings[name] = self.timings.get(name, 0.0) + time.time() - t
        return ran


def file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


# --------------------------------------------------------------------------- Table I


def table1_rows(frames: list[tuple[np.ndarray, Any]], index, camera, noise, trials: int, seed: int,
                progress: bool = True) -> tuple[list[dict], list[dict]]:
    """Table I over ``frames`` ((T_gt, PerceptionOutput) pairs), D and D+ from the same starts,
    by the paper's protocol: the local solver on the map's visible lane borders alone.

    Returns (rows, trials): rows as in ``report.json["table1"]``; one dict per trial with the
    ground truth, start and final poses (flattened 4×4, row-major) for an outside check.
    """
    rows, log = [], []
    for r, (nm, nd) in enumerate(noise):
        for costmap in ("d", "d+"):
            cfg = LocalizerConfig(costmap=costmap, route_bounds=False)
            row = single_frame_trials(frames, index, camera, cfg, nm, nd, trials, seed=seed + r, progress=progress,
                                      log=log)
            rows.append(row.as_dict())
    return rows, log


def write_trials_csv(path: Path, log: list[dict]) -> None:
    """One row per trial; the poses with 17 significant digits (float64 round-trips exactly, so an
    outside check recomputes Table I to the last digit: at 9 digits, poses hundreds of metres
    from the origin lose micrometres, as much as a mean z error's sixth digit)."""
    cols = ["noise_m", "noise_deg", "costmap", "trial", "frame", "points", "success"]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols + [f"{name}_{i}" for name in ("T_gt", "T_start", "T_final") for i in range(16)])
        for t in log:
            w.writerow([t[c] for c in cols] + [f"{v:.17g}" for name in ("T_gt", "T_start", "T_final") for v in t[name]])


def read_trials_csv(path: Path) -> list[dict]:
    """Inverse of :func:`write_trials_csv` (poses as (4,4) arrays)."""
    out = []
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            t = {"noise_m": float(row["noise_m"]), "noise_deg": float(row["noise_deg"]),
                 "costmap": row["costmap"], "trial": int(row["trial"]), "frame": int(row["frame"]),
                 "points": int(row["points"]), "success": row["success"] == "True"}
            for name in ("T_gt", "T_start", "T_final"):
                t[name] = np.array([float(row[f"{name}_{i}"]) for i in range(16)]).reshape(4, 4)
            out.append(t)
    return out


# --------------------------------------------------------------------------- report


def _fmt(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    return f"{v:.{digits}f}"


def table1_markdown(rows: list[dict]) -> str:
    paper = {(r["noise_m"], r["costmap"]): r for r in PAPER_TABLE1}
    lines = ["| noise (m / °) | cost map | s.r. % (paper) | lat m (paper) | z m (paper) | yaw ° (paper) | pitch ° (paper) | roll ° (paper) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        p = paper.get((r["noise_m"], r["costmap"]), {})
        cells = [f"±{r['noise_m']:g} / ±{r['noise_deg']:g}", r["costmap"],
                 f"{100 * r['success_rate']:.0f} ({100 * p['success_rate']:.0f})" if p else f"{100 * r['success_rate']:.0f}"]
        for c in ("lat", "z", "yaw", "pitch", "roll"):
            cells.append(f"{_fmt(r[c])} ({_fmt(p.get(c))})")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table1_paired_markdown(rows: list[dict]) -> str:
    """D+ − D per noise level (``report.json["table1_paired"]``), in points of success rate."""
    lines = ["| noise (m / °) | D+ − D, points | paired SE | SE of two independent rates | only D+ solved | only D solved |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| ±{r['noise_m']:g} / ±{r['noise_deg']:g} | {100 * r['diff']:+.1f} | {100 * r['se']:.1f} | "
                     f"{100 * r['se_unpaired']:.1f} | {r['dplus_only']} | {r['d_only']} |")
    return "\n".join(lines)


def table2_markdown(table2: dict) -> str:
    lines = ["| | " + " | ".join(f"{c} {'°' if c in ('yaw', 'pitch', 'roll') else 'm'}" for c in COMPONENTS) + " |",
             "|---|" + "---|" * len(COMPONENTS)]
    for stat in ("rmse", "mae"):
        lines.append(f"| **{stat.upper()}** paper | " + " | ".join(_fmt(PAPER_TABLE2[stat][c]) for c in COMPONENTS) + " |")
        for name in TABLE2_ROWS:
            if name in table2:
                lines.append(f"| {stat.upper()} {name} | " + " | ".join(_fmt(table2[name][stat][c], 3) for c in COMPONENTS) + " |")
    return "\n".join(lines)


def calibration_markdown(cal: dict) -> str:
    def pct(v):
        return _fmt(None if v is None else 100 * v, 1)

    return ("| | ECE % | ENCE % | ECE % raw | ENCE % raw | ENCE % if calibrated | ENCE % equal-width (raw, if calibrated) "
            "| drivable mIoU | light AP50 |\n"
            "|---|---|---|---|---|---|---|---|---|\n"
            f"| paper | {pct(PAPER_CALIBRATION['ece'])} | {pct(PAPER_CALIBRATION['ence'])} | – | – | – | – | – | – |\n"
            f"| here | {pct(cal.get('ece'))} | {pct(cal.get('ence'))} | {pct(cal.get('ece_raw'))} | "
            f"{pct(cal.get('ence_raw'))} | {pct(cal.get('ence_floor'))} | {pct(cal.get('ence_width'))} "
            f"({pct(cal.get('ence_width_raw'))}, {pct(cal.get('ence_width_floor'))}) | "
            f"{_fmt(cal.get('miou'), 3)} | {_fmt(cal.get('ap50'), 3)} |")


def write_report(out: Path, report: dict) -> Path:
    """``report.md`` (tables beside the paper's, figures embedded) and ``report.json``."""
    cfg = report["config"]
    md = [f"# sparseloc reproduction{' (quick)' if cfg.get('quick') else ''}", "",
          f"Drive: seed {cfg['seed']}, {report['drive']['length_km']:.2f} km, {report['drive']['frames']} frames; "
          f"held-out perception set: {report['calibration'].get('images', '?')} images (seed {cfg['seed'] + HELDOUT_SEED_OFFSET}); "
          f"network: `{report['checkpoint']}`; sparseloc {report['version']}.", "",
          "## Table I — single-image localization", "",
          f"{cfg['trials']} trials per row; success: |lat| < {SUCCESS_LAT_M} m and |yaw| < {SUCCESS_YAW_DEG}°; "
          "errors are means over successes. Paper values in parentheses.", "",
          table1_markdown(report["table1"]), "",
          *(["D+ against D over the same starts (each trial relocalizes one image from one start with "
             "both cost maps; the paired standard error is that of the per-trial differences):", "",
             table1_paired_markdown(report["table1_paired"]), ""] if report.get("table1_paired") else []),
          "## Table II — pose graph over the drive", "",
          "D+ and D: the network's perception with the uncertainty cost map (D+) or the arg-max "
          "borders (D); odometry: dead reckoning; oracle: the simulator's degraded ground truth as "
          "perception, D+. The paper reports D+.", "",
          table2_markdown(report["table2"]), "",
          *(["## Ablation — from the paper's pose graph to the default", "",
              "The paper's configuration, then one addition at a time (docs/backend.md); the same drive "
              "and perception. The last rows change only D+'s combination of distance and probability.", "",
              ablation_markdown(report["ablation"]), ""] if report.get("ablation") else []),
          "## Calibration (held-out perception set)", "",
          calibration_markdown(report["calibration"]), ""]
    captions = {"reprojection.png": "Map reprojected with the D+ estimate",
                "errors.png": "Error along the drive",
                "calibration.png": "Calibration",
                "softmax_vs_evidential.png": "Softmax twin vs. evidential network"}
    md += ["## Figures", ""]
    for name in report["figures"]:
        md += [f"### {captions.get(name, name)}", "", f"![{name}]({name})", ""]
    md += ["## Timings", "", "| stage | s |", "|---|---|"]
    md += [f"| {k} | {v:.1f} |" for k, v in report["timings"].items()]
    (out / "report.md").write_text("\n".join(md) + "\n")
    tmp = out / ".report.json.tmp"
    tmp.write_text(json.dumps(report, indent=2, allow_nan=True))
    os.replace(tmp, out / "report.json")
    return out / "report.md"


# --------------------------------------------------------------------------- the run


def reproduce(out: str | Path, config: ReproduceConfig = ReproduceConfig(), progress: bool = True,
              log: Callable[[str], None] = print) -> dict:
    """Run (or reuse) every stage and write the report; returns ``report.json``'s content."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stages = Stages(StageCache(out), log, code_digest())
    ckpt = Path(config.checkpoint) if config.checkpoint else Path(DEFAULT_CHECKPOINT)
    if not ckpt.is_file():
        raise InputError(ckpt, "network checkpoint not found" + ("" if config.checkpoint else
                               " (the shipped one is missing from the package; pass --checkpoint)"))
    ckpt_key = file_digest(ckpt)

    # 1. drive
    drive_dir = out / "drive"
    drive_key = {"seed": config.seed, "length_km": config.length_km}
    stages.run("drive", drive_key, [drive_dir / "sparseloc_sim.json"],
               lambda: simulate_drive_dataset(drive_dir, seed=config.seed, length_km=config.length_km,
                                              overwrite=True, progress=progress),
               step="[1/6]", doing=f"simulating the {config.length_km:g} km drive (seed {config.seed}) → {drive_dir}",
               what=f"drive: {drive_dir}")
    seq = read_lyft_sequence(drive_dir)
    hd = read_lanelet2(seq.map_path, seq.map_origin)
    index = MapIndex(hd)
    manifest = json.loads((drive_dir / "sparseloc_sim.json").read_text())

    # 2. held-out perception set
    held_dir = out / "heldout"
    held_key = {"seed": config.seed + HELDOUT_SEED_OFFSET, "images": config.heldout_images,
                "per_city": HELDOUT_IMAGES_PER_CITY, "generator": PERCEPTION_SET_VERSION}
    stages.run("heldout", held_key, [held_dir / "sparseloc_sim.json"],
               lambda: simulate_perception_dataset(held_dir, images=config.heldout_images, val_fraction=1.0,
                                                   images_per_city=HELDOUT_IMAGES_PER_CITY,
                                                   seed=config.seed + HELDOUT_SEED_OFFSET, overwrite=True,
                                                   progress=progress),
               step="[2/6]", doing=f"rendering {config.heldout_images} held-out perception images → {held_dir}",
               what="held-out perception set")

    # 3. network: D+ and D pose graphs, Table I frames
    runs = out / "runs"
    # the back end's settings are part of what a run depends on (defaults change between versions)
    backend_key = {c: repr(LocalizerConfig(costmap=c)) for c in ("d+", "d")}
    net_key = {"drive": drive_key, "checkpoint": ckpt_key, "trials": config.trials, "backend": backend_key,
               "noise": [list(n) for n in config.noise], "version": __version__, "ablation": config.ablation}
    abl_rows = ablation_rows() if config.ablation else []
    ablation_runs = {k: c for k, c in unique_configs(abl_rows).items()
                     if c not in (LocalizerConfig(costmap="d+"), LocalizerConfig(costmap="d"))}

    def network_stage() -> None:
        net = NetworkPerception(ckpt, camera_hw=(seq.camera.height, seq.camera.width))
        n_keep = min(config.trials, len(seq))
        keep = set(np.linspace(0, len(seq) - 1, n_keep).round().astype(int).tolist())
        kept: dict[int, Any] = {}

        def on_frame(k, p):
            if k in keep and p is not None:
                kept[k] = p

        main_runs = {"D+": LocalizerConfig(costmap="d+"), "D": LocalizerConfig(costmap="d")}
        res = localize_sequence_multi(seq, hd, net, {**main_runs, **ablation_runs},
                                      seed=config.seed, index=index, progress=progress, on_frame=on_frame)
        for name in main_runs:
            write_results(runs / name, seq, res[name], {"perception": "network", "checkpoint": str(ckpt),
                                                        "costmap": name})
        if abl_rows:
            known = {**main_runs, **ablation_runs}
            table = []
            for row in abl_rows:
                r = res[run_of(row, known)]
                table.append({k: row[k] for k in ("name", "costmap", "default", "kind")}
                             | {"additions": list(row["config"].additions()), "mae": r.metrics["mae"],
                                "rmse": r.metrics["rmse"], "max_lat": r.metrics.get("max_lat")})
            (out / "ablation.json").write_text(json.dumps(table, indent=1))
        frames = [(seq.T_world_vehicle[k], kept[k]) for k in sorted(kept)]
        log(f"[3/6] Table I: {len(config.noise)} noise levels × D, D+ × {config.trials} trials")
        rows, trials_log = table1_rows(frames, index, seq.camera, config.noise, config.trials, config.seed,
                                       progress=progress)
        write_trials_csv(out / "table1_trials.csv", trials_log)
        (out / "table1.json").write_text(json.dumps(rows, indent=1))

    stages.run("network", net_key, [runs / "D+" / "metrics.json", runs / "D" / "metrics.json",
                                    out / "table1.json", out / "table1_trials.csv"]
               + ([out / "ablation.json"] if abl_rows else []), network_stage,
               step="[3/6]", doing=f"network perception over {len(seq)} frames, pose graphs D+ and D",
               what="network runs and Table I", timing="network + Table I")

    # 4. oracle and odometry only
    def oracle_stage() -> None:
        r = localize_sequence(seq, hd, OraclePerception(seq, index, seed=config.seed),
                              LocalizerConfig(costmap="d+"), seed=config.seed, index=index, progress=progress)
        write_results(runs / "oracle", seq, r, {"perception": "oracle"})

    def odometry_stage() -> None:
        write_results(runs / "odometry", seq, dead_reckoning(seq, seed=config.seed), {"perception": "odometry"})

    stages.run("oracle", {"drive": drive_key, "version": __version__, "backend": backend_key},
               [runs / "oracle" / "metrics.json"], oracle_stage, step="[4/6]",
               doing="pose graph with oracle perception", what="oracle", timing="oracle + odometry")
    stages.run("odometry", {"drive": drive_key, "version": __version__}, [runs / "odometry" / "metrics.json"],
               odometry_stage, step="[4/6]", doing="dead reckoning (odometry only)", what="odometry",
               timing="oracle + odometry")

    # 5. calibration on the held-out set
    def calibration() -> None:
        cal = calibration_stage(ckpt, held_dir, out / "calibration.png")
        (out / "calibration.json").write_text(json.dumps(cal, indent=1))

    stages.run("calibration", {"heldout": held_key, "checkpoint": ckpt_key, "version": __version__},
               [out / "calibration.json", out / "calibration.png"], calibration, step="[5/6]",
               doing=f"calibration on the held-out set ({config.heldout_images} images)", what="calibration")
    timings = stages.timings

    # 6. figures and report
    t = time.time()
    log("[6/6] figures and report")
    table2 = {}
    trajectories = {}
    for name in TABLE2_ROWS:
        m = json.loads((runs / name / "metrics.json").read_text())
        table2[name] = {"rmse": m["rmse"], "mae": m["mae"], "max_lat": m.get("max_lat")}
        trajectories[name] = read_tum(runs / name / "trajectory.tum")[1]
    figures = make_figures(out, seq, index, trajectories, ckpt, config.figure_frames)
    cal = json.loads((out / "calibration.json").read_text())
    figures.insert(2, "calibration.png")
    timings["figures"] = time.time() - t
    report = {
        "version": __version__,
        "config": {**dataclasses.asdict(config), "noise": [list(n) for n in config.noise]},
        "checkpoint": str(ckpt),
        "drive": {"length_km": manifest["length_km"], "frames": manifest["frames"], "seed": manifest["seed"]},
        "table1": json.loads((out / "table1.json").read_text()),
        "table1_paired": [p.as_dict() for p in paired_differences(read_trials_csv(out / "table1_trials.csv"))],
        "table2": table2,
        "calibration": cal,
        "ablation": json.loads((out / "ablation.json").read_text()) if abl_rows else [],
        "paper": {"table1": PAPER_TABLE1, "table2": PAPER_TABLE2, "calibration": PAPER_CALIBRATION},
        "figures": figures,
        "timings": timings,
    }
    write_report(out, report)
    return report


def calibration_stage(checkpoint: Path, data_dir: Path, plot_path: Path) -> dict:
    """ECE, ENCE, mIoU, AP50 (and the per-bin values) of the network on ``data_dir``'s val
    split; writes the calibration plot."""
    _, summary = calibrate(checkpoint, data_dir, "val", plot=plot_path)
    return summary


def make_figures(out: Path, seq, index, trajectories: dict, ckpt: Path, figure_frames: int = 4) -> list[str]:
    """reprojection.png, errors.png, softmax_vs_evidential.png; returns the names written."""
    names = []
    net = Perception.from_checkpoint(ckpt)
    ks = np.linspace(0, len(seq) - 1, figure_frames + 2).round().astype(int)[1:-1]
    images = []
    for k in ks:
        img = cv2.imread(str(seq.images[k]), cv2.IMREAD_COLOR)
        images.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    outs = net.predict(images)
    est = trajectories["D+"]
    panels = [FramePanel(im, o, est[k], f"frame {k}") for im, o, k in zip(images, outs, ks)]
    plot_reprojection(out / "reprojection.png", panels, index, seq.camera)
    names.append("reprojection.png")

    steps = np.linalg.norm(np.diff(seq.T_world_vehicle[:, :3, 3], axis=0), axis=1)
    dist = np.concatenate([[0], np.cumsum(steps)])
    plot_errors_along(out / "errors.png", dist,
                      {name: errors_along(seq.T_world_vehicle, T) for name, T in trajectories.items()},
                      title="error along the drive")
    names.append("errors.png")

    twin = softmax_twin(ckpt)
    if twin is not None:
        soft = twin.predict(images[:2])
        plot_softmax_vs_evidential(out / "softmax_vs_evidential.png", images[:2], soft, outs[:2])
        names.append("softmax_vs_evidential.png")
    return names


def softmax_twin(ckpt: Path):
    """The softmax twin shipped beside a checkpoint (``<name>_softmax.pt``), or None."""
    twin = ckpt.with_name(ckpt.stem + "_softmax.pt")
    return Perception.from_checkpoint(twin) if twin.is_file() else None


__all__ = ["PAPER_CALIBRATION", "PAPER_TABLE1", "PAPER_TABLE2", "ReproduceConfig", "StageCache",
           "read_trials_csv", "reproduce", "table1_markdown", "table1_rows", "table2_markdown",
           "write_report", "write_trials_csv"]
