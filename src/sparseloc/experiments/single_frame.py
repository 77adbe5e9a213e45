"""Single-image localization trials (the paper's Table I) and ``sparseloc single-frame``.

Each trial starts from a ground-truth pose perturbed by uniform noise — ±noise_m on lon, lat and
z, ±noise_deg on yaw, pitch and roll, in the vehicle frame — and relocalizes the image with lane
borders only. Success: final |lat| < 0.5 m and |yaw| < 2.5°. Errors are averaged over successes.

``method="local"`` is the paper's solver (Levenberg–Marquardt from the start,
:func:`~sparseloc.backend.localizer.localize_single_frame`); ``method="search"`` puts the global
search of :mod:`sparseloc.backend.search` in front of it. ``ground`` adds the map's road plane.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..backend.localizer import LocalizerConfig, localize_single_frame
from ..backend.search import SearchConfig, global_search
from ..errors import InputError
from ..geometry import matrices_from_xyz_ypr, pose_error

METHODS = ("search", "local")

SUCCESS_LAT_M = 0.5
SUCCESS_YAW_DEG = 2.5


@dataclass(frozen=True)
class TrialSummary:
    """One row of Table I."""

    noise_m: float
    noise_deg: float
    costmap: str
    trials: int
    success_rate: float
    lat: float
    z: float
    yaw: float
    pitch: float
    roll: float

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def perturbations(n: int, noise_m: float, noise_deg: float, seed: int) -> np.ndarray:
    """(n,4,4) uniform pose perturbations ``T_gt_start`` in the vehicle frame."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-noise_m, noise_m, (n, 3))
    ypr = np.radians(rng.uniform(-noise_deg, noise_deg, (n, 3)))
    return matrices_from_xyz_ypr(xyz, ypr)


def prior_sigma_for(noise_m: float, noise_deg: float) -> np.ndarray:
    """(6,) [ω rad, v m] sigmas of the start's known uncertainty: uniform ±a has σ = a/√3 (what
    a user's GNSS/IMU prior gives)."""
    return np.concatenate([np.full(3, np.radians(noise_deg)), np.full(3, noise_m)]) / np.sqrt(3.0)


def single_frame_trials(frames, index, camera, config: LocalizerConfig, noise_m: float, noise_deg: float,
                        trials: int, seed: int = 0, progress: bool = False,
                        log: list | None = None, method: str = "local", ground: bool = False,
                        seconds: list | None = None, search: SearchConfig | None = None) -> TrialSummary:
    """Run ``trials`` relocalizations over ``frames`` (list of (T_gt (4,4), PerceptionOutput)),
    cycling through the frames; returns the Table I row. With ``log`` every trial is appended
    to it as a dict (frame, points, success, and the ground-truth, start and final poses); with
    ``seconds`` the wall time of each trial. ``method``: one of :data:`METHODS`; ``search``: the
    global search's settings (``method="search"``)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    D = perturbations(trials, noise_m, noise_deg, seed)
    prior = prior_sigma_for(noise_m, noise_deg)
    name = "D+" if config.costmap == "d+" else "D"
    errs, ok = [], []
    for i in tqdm(range(trials), desc=f"single frame ±{noise_m} m/±{noise_deg}° {name}", unit="trial",
                  disable=not progress, leave=False):
        T_gt, per = frames[i % len(frames)]
        T_start = T_gt @ D[i]
        t0 = time.perf_counter()
        if method == "search":
            res = global_search(index, camera, per, T_start, prior, config, search, ground=ground)
            T, n = res.T_world_vehicle, res.points
        else:
            T, _, n = localize_single_frame(index, camera, per, T_start, config, prior_sigma=prior, ground=ground)
        if seconds is not None:
            seconds.append(time.perf_counter() - t0)
        e = pose_error(T_gt, T)
        good = bool(n > 0 and abs(e.lat) < SUCCESS_LAT_M and abs(np.degrees(e.yaw)) < SUCCESS_YAW_DEG)
        ok.append(good)
        if good:
            errs.append(np.abs(e.as_array(degrees=True)))
        if log is not None:
            log.append({"noise_m": noise_m, "noise_deg": noise_deg, "costmap": name, "trial": i,
                        "frame": int(i % len(frames)), "points": int(n), "success": good,
                        "T_gt": np.asarray(T_gt).ravel().tolist(), "T_start": T_start.ravel().tolist(),
                        "T_final": np.asarray(T).ravel().tolist()})
    E = np.array(errs).reshape(-1, 6)
    mean = E.mean(axis=0) if len(E) else np.full(6, np.nan)
    return TrialSummary(noise_m, noise_deg, name, trials, float(np.mean(ok)), float(mean[1]),
                        float(mean[2]), float(mean[3]), float(mean[4]), float(mean[5]))


@dataclass(frozen=True)
class PairedDifference:
    """D+'s success rate minus D's over the same starts (one Table I noise level).

    Both cost maps relocalize the same images from the same perturbed starts, so each trial
    gives a pair of outcomes; the difference's standard error is that of the mean of the
    per-trial differences d_i = s_i(D+) − s_i(D) ∈ {−1, 0, 1}: ``se = std(d, ddof=1) / √n``.
    Trials both solve (or both miss) add nothing to it, which makes it smaller than the error of
    two independent rates, √(p₁(1−p₁)/n + p₂(1−p₂)/n), whenever the outcomes are correlated.

    Attributes:
        noise_m, noise_deg: the noise level.
        trials: n.
        diff: mean of d (a fraction; ×100 for points).
        se: its paired standard error.
        se_unpaired: the two-independent-rates error, for comparison.
        dplus_only, d_only: trials only D+ (only D) solved.
    """

    noise_m: float
    noise_deg: float
    trials: int
    diff: float
    se: float
    se_unpaired: float
    dplus_only: int
    d_only: int

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def paired_differences(trials: list[dict]) -> list[PairedDifference]:
    """:class:`PairedDifference` per noise level of a Table I trial log (dicts with ``noise_m``,
    ``noise_deg``, ``costmap`` "D+" / "D", ``trial`` and ``success``, as
    :func:`single_frame_trials` logs them and ``table1_trials.csv`` stores them), in the order
    the noise levels first appear.

    Raises:
        ValueError: a noise level whose D+ and D trials are not the same trial numbers.
    """
    levels: dict[tuple[float, float], dict[str, dict[int, bool]]] = {}
    for t in trials:
        key = (float(t["noise_m"]), float(t["noise_deg"]))
        levels.setdefault(key, {"D+": {}, "D": {}})[t["costmap"]][int(t["trial"])] = bool(t["success"])
    out = []
    for (nm, nd), by in levels.items():
        if set(by["D+"]) != set(by["D"]) or not by["D"]:
            raise ValueError(f"Table I trials at ±{nm:g} m/±{nd:g}°: D+ and D need the same trials "
                             f"(D+ {len(by['D+'])}, D {len(by['D'])})")
        ids = sorted(by["D"])
        a = np.array([by["D+"][i] for i in ids], float)
        b = np.array([by["D"][i] for i in ids], float)
        d, n = a - b, len(ids)
        se = float(np.std(d, ddof=1) / np.sqrt(n)) if n > 1 else float("nan")
        pa, pb = a.mean(), b.mean()
        out.append(PairedDifference(nm, nd, n, float(d.mean()), se,
                                    float(np.sqrt((pa * (1 - pa) + pb * (1 - pb)) / n)),
                                    int(np.sum(d > 0)), int(np.sum(d < 0))))
    return out


@dataclass(frozen=True)
class SingleFrameOptions:
    """What ``sparseloc single-frame`` is asked for (see its ``--help``)."""

    sequence: str | Path
    perception: str | Path            # "oracle" or a checkpoint path
    noise_m: float
    noise_deg: float
    map_path: str | Path | None = None
    origin: object = None             # a GeoOrigin, or None for the frame rule
    costmap: str = "d+"
    trials: int = 200
    seed: int = 0
    method: str = "search"
    ground: bool = True
    frames: int | None = None         # images the trials cycle through (default: min(trials, len))
    route_bounds: bool = True         # also the way ahead's unpainted bounds (LocalizerConfig.route_bounds)
    compare: bool = False             # also the other cost map from the same starts, and D+ − D


def single_frame_job(opts: SingleFrameOptions, progress: bool = False) -> dict:
    """Table I on one Lyft-format sequence: read it and its map, perceive evenly spaced frames,
    run the trials. Returns the summary (the :class:`TrialSummary` fields, ``method``,
    ``ground``, ``route_bounds``, ``frames``, ``median_seconds`` per trial). With ``compare``
    the other cost map runs from the same starts on the same perception: its row is ``other``
    and D+ − D with its paired standard error ``paired`` (:class:`PairedDifference`).

    Raises:
        InputError: bad sequence, map or checkpoint, a sequence without ground-truth poses,
            non-positive noise or trials.
    """
    from ..datasets import read_lyft_sequence
    from ..maps import MapIndex, read_map
    from ..run import NetworkPerception, oracle_index
    from ..sim.oracle import OraclePerception

    if not (opts.noise_m > 0 and opts.noise_deg > 0):
        raise InputError(None, f"--noise must be two positive numbers (m, deg), got {opts.noise_m} {opts.noise_deg}")
    if opts.trials < 1:
        raise InputError(None, f"--trials must be at least 1, got {opts.trials}")
    if opts.method not in METHODS:
        raise InputError(None, f"--method must be one of {', '.join(METHODS)}, got {opts.method!r}")
    seq = read_lyft_sequence(opts.sequence)
    if seq.T_world_vehicle is None:
        raise InputError(opts.sequence, "the sequence has no ground-truth ego poses: single-image "
                                        "trials start from perturbed true poses")
    mp = opts.map_path or seq.map_path
    if mp is None:
        raise InputError(opts.sequence, "no map.osm in the sequence: pass --map MAP")
    hd, _ = read_map(mp, opts.origin, seq.map_origin)
    index = MapIndex(hd)
    oracle = str(opts.perception) == "oracle"
    perceive = (OraclePerception(seq, oracle_index(seq, index, opts.origin), seed=opts.seed) if oracle
                else NetworkPerception(opts.perception, camera_hw=(seq.camera.height, seq.camera.width)))
    n = min(opts.frames or opts.trials, len(seq))
    ks = sorted(set(np.linspace(0, len(seq) - 1, n).round().astype(int).tolist()))
    frames = [(seq.T_world_vehicle[k], perceive(k, seq.images[k]))
              for k in tqdm(ks, desc="perception", unit="frame", disable=not progress, leave=False)]
    kinds = [opts.costmap.lower()] + ([next(k for k in ("d+", "d") if k != opts.costmap.lower())]
                                      if opts.compare else [])
    rows, logs, seconds = [], [], []
    for kind in kinds:
        cfg = LocalizerConfig(costmap=kind, route_bounds=opts.route_bounds)
        log: list[dict] = []
        rows.append(single_frame_trials(frames, index, seq.camera, cfg, opts.noise_m, opts.noise_deg, opts.trials,
                                        seed=opts.seed, progress=progress, method=opts.method, ground=opts.ground,
                                        seconds=seconds if not logs else None, log=log))
        logs.append(log)
    out = {**rows[0].as_dict(), "method": opts.method, "ground": opts.ground, "route_bounds": opts.route_bounds,
           "frames": len(frames),
           "perception": "oracle" if oracle else str(opts.perception),
           "median_seconds": float(np.median(seconds))}
    if opts.compare:
        out["other"] = rows[1].as_dict()
        out["paired"] = paired_differences(logs[0] + logs[1])[0].as_dict()
    return out
