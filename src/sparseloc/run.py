"""The main job: a drive sequence and a map in, poses with covariances out (``sparseloc localize``).

Reads the sequence (Lyft Level 5 format, simulated or real), takes perception from the oracle
(the simulator's ground truth, degraded) or from a network checkpoint, runs the streaming
:class:`~sparseloc.backend.localizer.Localizer` and writes the trajectory, the ground truth,
metrics and the error plot.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

import gtsam
import numpy as np
from tqdm import tqdm

from .backend.hypotheses import HypothesesConfig, StartHypotheses
from .backend.localizer import BACKENDS, DEFAULT_PRIOR_SIGMA, Localizer, LocalizerConfig
from .backend.search import check_lane
from .backend.start import aligned_start, searched_start
from .datasets import read_lyft_sequence, sequence_odometry, step_sigmas
from .datasets.sequence import Odometry, Sequence
from .errors import FrameError, InputError, Interrupted, LocalizationError
from .evaluation import trajectory_metrics, write_tum
from .evaluation.metrics import errors_along
from .evaluation.plots import plot_errors_along
from .maps import GeoOrigin, MapIndex, read_map
from .observation import PerceptionOutput
from .sim.oracle import GROUNDTRUTH, OraclePerception

NO_MAP_WARN_FRAMES = 25       # frames in a row without a map factor before the run warns (5 s at 5 Hz)
OVERLAP_CHECK_M = 50.0        # m of the dead-reckoned start that must lie on the map's roads


@dataclass(frozen=True)
class RecoveryConfig:
    """Starting from a poor fix and noticing a lost lane (see :func:`localize_sequence_multi`).

    ``init_frames``: frames the start's global search runs on (its candidates compared on all).
    The lane check (:func:`~sparseloc.backend.search.check_lane`) runs every ``check_every``
    frames with perception from frame ``check_from`` on (``check_every = 0``: no checks). When
    the image fits a pose ``min_shift_m`` or more beside the window's ``ratio`` times better, a
    lane race starts: a second pose graph from that pose runs beside the window's, both scored
    on every image, until one falls ``race.margin`` behind or ``race.max_s`` pass (then the
    window's is kept); the car's estimate is the window's until it is dropped (docs/backend.md,
    "The lane race"). ``lane_weight``: the ego-lane term
    (:func:`~sparseloc.backend.search.lane_term`) in the start's search, the checks and the
    races: lanes with the same borders look alike, the network's direct / alternative classes do
    not (docs/backend.md, "Recovery"). ``hypotheses``: after a searched start, that start moved
    along the road, each with its own pose graph until the images choose
    (:class:`~sparseloc.backend.hypotheses.StartHypotheses`; None: the start as found)."""

    init_frames: int = 5
    lane_weight: float = 1.0
    check_every: int = 5
    check_from: int = 10
    lat_sigma_m: float = 1.8
    min_shift_m: float = 2.0
    ratio: float = 2.0
    race: HypothesesConfig = HypothesesConfig(margin=90.0, max_s=8.0)
    hypotheses: HypothesesConfig | None = HypothesesConfig()


def gnss_noise(sigma_m: float, sigma_deg: float) -> np.ndarray:
    """(6,) [ω rad, v m] sigmas of a GNSS-grade start: ``sigma_m`` on lon and lat, ``sigma_deg``
    on yaw; height, pitch and roll as the default start (DEFAULT_PRIOR_SIGMA / 2)."""
    s = DEFAULT_PRIOR_SIGMA / 2
    return np.array([s[0], s[1], np.radians(sigma_deg), sigma_m, sigma_m, s[5]])


def inject_jump(odo: Odometry, t: float, dx: float, dy: float) -> Odometry:
    """A copy of ``odo`` whose step ending at time ``t`` moved ``dx`` m further forward and
    ``dy`` m further left (a test of the lost-lane recovery: the odometry teleports the car)."""
    i = int(np.argmin(np.abs(odo.t_to - t)))
    if abs(odo.t_to[i] - t) > 1e-6:
        raise InputError(None, f"--inject-jump: no odometry step ends at t = {t:.3f} s")
    deltas = odo.deltas.copy()
    J = np.eye(4)
    J[:2, 3] = dx, dy
    deltas[i] = deltas[i] @ J
    return dataclasses.replace(odo, deltas=deltas)


class NetworkPerception:
    """Perception from a trained network checkpoint, frame by frame."""

    def __init__(self, checkpoint: str | Path, device: str = "cpu", camera_hw: tuple[int, int] | None = None):
        from .perception.inference import Perception

        self.net = Perception.from_checkpoint(checkpoint, device=device)
        self.camera_hw = camera_hw   # (H, W) of the calibration: frames of another size are refused

    def __call__(self, k: int, image_path: Path) -> PerceptionOutput:
        return self.net.predict([image_path], expected_hw=self.camera_hw)[0]


@dataclass(frozen=True)
class LocalizationResult:
    timestamps: np.ndarray
    poses: np.ndarray          # (N,4,4)
    covariances: np.ndarray    # (N,6,6)
    border_points: np.ndarray
    lights: np.ndarray
    metrics: dict | None
    odometry_emulated: bool
    odometry_scale: np.ndarray | None = None   # (N,) the online estimate of the wheel-odometry
                                               # scale after each frame (None: not estimated)
    odometry_yaw_bias: np.ndarray | None = None   # (N,) rad/s, the online estimate of its yaw-rate
                                                  # bias after each frame (None: not estimated)
    skipped_frames: tuple[int, ...] = ()   # frames whose input was unusable (localized by odometry)
    frames_without_map: int = 0            # frames with perception that added no map factor
    rejected_lights: int = 0               # light associations refused by the innovation gate
    reinitialisations: tuple[dict, ...] = ()   # {frame, t, reason, decided_frame, decided_t} of each
    lane_races: tuple[dict, ...] = ()          # every lane race: the same and ``kept`` (window / rival)
    start_hypotheses: dict | None = None       # StartHypotheses.summary() of a searched start


def initial_pose(seq: Sequence, seed: int = 0, init_noise: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The prior pose every run of ``seq`` starts from (the first ground-truth pose with seeded
    noise, a GNSS fix) and the sigmas of that noise (default DEFAULT_PRIOR_SIGMA / 2)."""
    rng = np.random.default_rng(seed)
    noise_sigma = DEFAULT_PRIOR_SIGMA / 2 if init_noise is None else np.asarray(init_noise, dtype=float)
    xi = rng.normal(size=6) * noise_sigma
    return seq.T_world_vehicle[0] @ gtsam.Pose3.Expmap(xi).matrix(), noise_sigma


def dead_reckoning(seq: Sequence, seed: int = 0, init_noise: np.ndarray | None = None) -> LocalizationResult:
    """Odometry alone: the measured steps composed from the same prior pose as
    :func:`localize_sequence` (no map, no camera). Frames without a measured step keep the
    previous pose. Covariances are NaN (not estimated)."""
    if seq.T_world_vehicle is None:
        raise InputError(seq.root, "no ground-truth poses: an initial pose is needed")
    odo, _, emulated = sequence_odometry(seq, seed)
    T, _ = initial_pose(seq, seed, init_noise)
    step_of = {round(float(t), 6): i for i, t in enumerate(odo.t_to)}
    N = len(seq)
    poses = np.zeros((N, 4, 4))
    for k in range(N):
        i = step_of.get(round(float(seq.timestamps[k]), 6))
        if k > 0 and i is not None:
            T = T @ odo.deltas[i]
        poses[k] = T
    zeros = np.zeros(N, int)
    return LocalizationResult(seq.timestamps.copy(), poses, np.full((N, 6, 6), np.nan), zeros, zeros,
                              trajectory_metrics(seq.T_world_vehicle, poses), emulated)


def map_overlap_problem(index: MapIndex, seq: Sequence, T0: np.ndarray, odo: Odometry,
                        config: LocalizerConfig, max_offset: float = 2.0) -> str | None:
    """Why the drive cannot be localized in this map, or None when it overlaps the map.

    The first pose (the prior ``T0``) must see lane-border points or traffic lights of the map
    within range, and at least half of the poses dead-reckoned over the first
    :data:`OVERLAP_CHECK_M` m must stand in a road lanelet heading its way
    (:meth:`MapIndex.on_road`, ``max_offset`` m beside it for the prior's and the odometry's
    error). A map read about the wrong origin, or of another place, fails this.
    """
    rng = max(config.border_range, config.light_range)
    vis = index.visible(T0, seq.camera, max_range=rng)
    poses = [np.asarray(T0, dtype=float)]
    travelled = 0.0
    for d in odo.deltas:
        if travelled >= OVERLAP_CHECK_M:
            break
        poses.append(poses[-1] @ d)
        travelled += float(np.linalg.norm(d[:3, 3]))
    on = float(np.mean([index.on_road(T, max_offset=max_offset) for T in poses]))
    if (len(vis.points) or len(vis.lights)) and on >= 0.5:
        return None
    lo, hi = index.map.extent()
    x, y = float(T0[0, 3]), float(T0[1, 3])
    what = ("sees no lane border or traffic light of the map within "
            f"{rng:.0f} m" if not (len(vis.points) or len(vis.lights)) else
            f"is on one of the map's roads for only {100 * on:.0f} % of its first {OVERLAP_CHECK_M:.0f} m")
    return (f"the drive (first pose at {x:.1f}, {y:.1f} m) is outside the map (extent x {lo[0]:.0f} … {hi[0]:.0f}, "
            f"y {lo[1]:.0f} … {hi[1]:.0f} m): it {what}; pass --origin or check the map")


def localize_sequence(seq: Sequence, hd, perception: Callable[[int, Path], PerceptionOutput] | None,
                      config: LocalizerConfig = LocalizerConfig(), *, seed: int = 0,
                      init_noise: np.ndarray | None = None, progress: bool = True,
                      blackout: tuple[float, float] | None = None,
                      index: MapIndex | None = None, skip_bad_frames: bool = False,
                      check_overlap: bool = True, search_start: bool = False,
                      recovery: RecoveryConfig | None = None,
                      jump: tuple[int, float, float] | None = None) -> LocalizationResult:
    """Localize every frame of ``seq`` in ``hd``.

    Args:
        perception: frame index, image path → PerceptionOutput; None runs odometry only.
        init_noise: (6,) sigmas [ω, v] of the noise added to the first ground-truth pose to make
            the prior (a GNSS fix); default DEFAULT_PRIOR_SIGMA / 2. Zero for an exact start.
        blackout: (start, end) seconds from the first frame without perception (a test of
            recovery).
        index: a MapIndex of ``hd`` already built (else one is built).
        skip_bad_frames: a frame whose perception input is unusable (``InputError``: corrupt or
            missing image, wrong size) is localized by odometry alone, with a warning on stderr,
            and listed in ``skipped_frames``; without it the run stops there.
        search_start, recovery, jump: see :func:`localize_sequence_multi`.
    Raises:
        FrameError: a frame's input is unusable (without ``skip_bad_frames``).
        LocalizationError: the pose graph became singular.
        Both carry ``partial``: ``{"estimate": LocalizationResult}`` of the frames before that
        one (None at frame 0).
    """
    return localize_sequence_multi(seq, hd, perception, {"estimate": config}, seed=seed,
                                   init_noise=init_noise, progress=progress, blackout=blackout,
                                   index=index, skip_bad_frames=skip_bad_frames,
                                   check_overlap=check_overlap, search_start=search_start,
                                   recovery=recovery, jump=jump)["estimate"]


def localize_sequence_multi(seq: Sequence, hd, perception: Callable[[int, Path], PerceptionOutput] | None,
                            configs: Mapping[str, LocalizerConfig], *, seed: int = 0,
                            init_noise: np.ndarray | None = None, progress: bool = True,
                            blackout: tuple[float, float] | None = None,
                            index: MapIndex | None = None,
                            on_frame: Callable[[int, PerceptionOutput | None], None] | None = None,
                            relocalize_first: bool = True,
                            skip_bad_frames: bool = False,
                            check_overlap: bool = True, search_start: bool = False,
                            recovery: RecoveryConfig | None = None,
                            jump: tuple[int, float, float] | None = None) -> dict[str, LocalizationResult]:
    """Several localizers over one pass of the perception (each frame's perception runs once).

    Every localizer starts from the same noisy prior and gets the same odometry, so the results
    differ only by their configs (e.g. the D and D+ cost maps). ``on_frame(k, perception)`` sees
    each frame's perception (to keep some for other experiments). With ``relocalize_first`` the
    prior is first aligned with the first images (:func:`~sparseloc.backend.start.aligned_start`:
    a GNSS fix can be a metre off, and the smoother alone may then settle in the neighbouring
    lane). Other arguments as :func:`localize_sequence` (a :class:`FrameError`'s ``partial``
    holds every config's results of the frames before the bad one).

    With ``check_overlap`` (and perception) the drive's start must overlap the map
    (:func:`map_overlap_problem`), else InputError before the first frame. During the run a
    warning goes to stderr (once) when :data:`NO_MAP_WARN_FRAMES` frames in a row add no map
    factor; ``frames_without_map`` counts all such frames. Ctrl-C (or SIGTERM turned into
    KeyboardInterrupt) raises :class:`~sparseloc.errors.Interrupted` with the frames done.

    ``search_start``: the prior is metres and degrees off (a GNSS-grade fix, its uncertainty
    ``init_noise``): :func:`~sparseloc.backend.start.searched_start` searches longitudinal offsets
    too and stands on the road plane, on each of the first ``recovery.init_frames`` images, and
    the candidate of least objective summed over them is kept; the map-overlap
    check then runs from the pose found (failing it, from the fix itself, with a warning; InputError
    when both fail); ``recovery.hypotheses`` then runs that start at several offsets along and
    across the road until the images choose one (:class:`~sparseloc.backend.hypotheses.StartHypotheses`; the
    frames before the choice are written from the kept one's pose graph, ``start_hypotheses`` in
    the result). ``recovery``: the lost-lane check (:class:`RecoveryConfig`; None: none; it starts
    once the start hypotheses are decided). ``jump``: ``(frame, dx, dy)`` adds a teleport to
    the odometry step ending at that frame (:func:`inject_jump`, a test).
    """
    if seq.T_world_vehicle is None:
        raise InputError(seq.root, "no ground-truth poses: an initial pose is needed (not supported yet)")
    if not configs:
        raise ValueError("no localizer configs")
    odo, model, emulated = sequence_odometry(seq, seed)
    if jump is not None:
        if not 0 < jump[0] < len(seq):
            raise InputError(None, f"--inject-jump: frame {jump[0]} is not in 1 … {len(seq) - 1}")
        odo = inject_jump(odo, float(seq.timestamps[jump[0]]), jump[1], jump[2])
    sig = step_sigmas(odo, model)
    T0, noise_sigma = initial_pose(seq, seed, init_noise)
    rec = recovery or RecoveryConfig(check_every=0)
    index = index or MapIndex(hd)
    prior_sigma = np.maximum(noise_sigma, 1e-3) * 2
    N = len(seq)
    if perception is not None and check_overlap and not search_start:
        problem = map_overlap_problem(index, seq, T0, odo, next(iter(configs.values())))
        if problem:
            raise InputError(None, problem)
    out = {name: (np.zeros((N, 4, 4)), np.zeros((N, 6, 6)), np.zeros(N, int), np.zeros(N, int), np.ones(N),
                  np.zeros(N)) for name in configs}
    no_map = {name: np.zeros(N, bool) for name in configs}
    rejected = {name: np.zeros(N, int) for name in configs}
    reinits: dict[str, list[dict]] = {name: [] for name in configs}
    raced: dict[str, list[dict]] = {name: [] for name in configs}   # every lane race, decided
    warned: set[str] = set()
    skipped: list[int] = []
    hyps: dict[str, StartHypotheses] = {}     # the start's hypotheses along the road, by config
    races: dict[str, dict] = {}               # the lane race under way (its start), by config

    def store(name: str, k: int, est, scale_k: float, yaw_bias_k: float) -> None:
        poses, covs, npts, nl, scale, yaw_bias = out[name]
        poses[k], covs[k], npts[k], nl[k] = est.pose, est.covariance, est.border_points, est.lights
        scale[k], yaw_bias[k] = scale_k, yaw_bias_k
        rejected[name][k] = est.rejected_lights
        no_map[name][k] = perception is not None and k not in skipped and est.border_points == 0 and est.lights == 0

    def settle(name: str) -> None:
        """The frames so far from the best start hypothesis's own pose graph."""
        for j, (est, scale_j, yaw_bias_j) in enumerate(hyps[name].history.get(hyps[name].best, ())):
            store(name, j, est, scale_j, yaw_bias_j)

    def results(n: int) -> dict[str, LocalizationResult]:
        """The results of frames 0 … n − 1."""
        for name in hyps:
            if locs[name] is hyps[name]:   # still undecided: the best so far
                settle(name)
        gt = seq.T_world_vehicle[:n]
        return {name: LocalizationResult(seq.timestamps[:n].copy(), poses[:n].copy(), covs[:n].copy(),
                                         npts[:n].copy(), nl[:n].copy(), trajectory_metrics(gt, poses[:n]),
                                         emulated,
                                         scale[:n].copy() if configs[name].estimate_scale else None,
                                         yaw_bias[:n].copy() if configs[name].estimate_yaw_bias else None,
                                         tuple(k for k in skipped if k < n), int(no_map[name][:n].sum()),
                                         int(rejected[name][:n].sum()),
                                         tuple(r for r in reinits[name] if r["frame"] < n),
                                         tuple(r for r in raced[name] if r["frame"] < n),
                                         hyps[name].summary() if name in hyps else None)
                for name, (poses, covs, npts, nl, scale, yaw_bias) in out.items()}

    early: dict[int, PerceptionOutput | None] = {}   # frames the start's search perceived

    def perceive(k: int) -> PerceptionOutput | None:
        if k in early:
            return early.pop(k)
        try:
            return perception(k, seq.images[k])
        except InputError as e:
            if not skip_bad_frames:
                raise FrameError(e.source, e.problem, k, results(k) if k > 0 else None) from None
            skipped.append(k)
            tqdm.write(f"warning: frame {k} skipped (localized by odometry alone): {e}", file=sys.stderr)
            return None

    first = perceive(0) if (perception is not None and relocalize_first) else None

    def perceive_early(k: int) -> PerceptionOutput | None:   # a frame the start uses, kept for the run
        if k not in early:
            try:
                early[k] = perception(k, seq.images[k])
            except InputError as e:
                if not skip_bad_frames:
                    raise FrameError(e.source, e.problem, k, None) from None
                return None          # skipped (and said) in its turn
        return early[k]

    step_of = {round(float(t), 6): i for i, t in enumerate(odo.t_to)}   # odometry steps by the frame they end at
    locs = {}
    for name, cfg in configs.items():
        locs[name] = Localizer(hd, seq.camera, cfg, index)
        start, sigma = T0, prior_sigma
        if first is not None and search_start:
            start, confident = searched_start(index, seq, cfg, first, T0, noise_sigma, odo, step_of,
                                              rec.init_frames, perceive_early, rec.lane_weight)
            sigma = DEFAULT_PRIOR_SIGMA if confident else prior_sigma
            problem = map_overlap_problem(index, seq, start, odo, cfg) if check_overlap else None
            if problem:   # the drive must overlap the map from the found start, else from the fix itself
                fix_problem = map_overlap_problem(index, seq, T0, odo, cfg)
                if fix_problem:
                    raise InputError(None, f"from the start the search found (--init-sigma): {problem}; "
                                           f"from the fix itself: {fix_problem}")
                tqdm.write(f"warning: {name}: the drive from the start the search found (--init-sigma) leaves "
                           "the map's roads; starting from the fix itself", file=sys.stderr)
                start, sigma = T0, prior_sigma
            if rec.hypotheses is not None:   # the start moved along the road, the images choosing
                hyps[name] = locs[name] = StartHypotheses.start(
                    lambda cfg=cfg: Localizer(hd, seq.camera, cfg, index), index, seq.timestamps[0], start, sigma,
                    rec.hypotheses)
                continue
        elif first is not None:   # align the prior with the first images (the global search on each)
            start = aligned_start(index, seq, cfg, first, T0, noise_sigma, odo, step_of, rec.init_frames,
                                  perceive_early, rec.lane_weight)
        locs[name].initialize(seq.timestamps[0], start, sigma)
    t0 = seq.timestamps[0]
    k = 0
    try:
        for k in tqdm(range(N), desc="localizing", unit="frame", disable=not progress):
            t = float(seq.timestamps[k])
            dark = blackout is not None and blackout[0] <= t - t0 < blackout[1]
            if k == 0 and relocalize_first:
                p = None if dark else first
            else:
                p = perceive(k) if (perception is not None and not dark) else None
            if on_frame is not None:
                on_frame(k, p)
            i = step_of.get(round(t, 6))
            delta = odo.deltas[i] if (k > 0 and i is not None) else None
            for name in locs:
                loc = locs[name]
                try:
                    est = loc.step(t, p, delta, sig[i] if i is not None else None)
                    if isinstance(loc, StartHypotheses) and loc.resolved:
                        if hyps.get(name) is loc:
                            settle(name)
                        else:                              # a lane race decided
                            won = loc.best != (0.0, 0.0)
                            r = {**races[name], "decided_frame": k, "decided_t": round(t - float(t0), 3)}
                            raced[name].append({**r, "kept": "rival" if won else "window"})
                            if won:
                                reinits[name].append({**r, "reason": r["reason"] + (
                                    f"; its pose graph fitted the images better until frame {k}")})
                        locs[name] = loc = loc.localizer
                except RuntimeError as e:   # GTSAM: indeterminate (singular) linear system
                    raise LocalizationError(f"{name}: the pose graph became singular at frame {k} "
                                            f"(t = {t:.2f} s): {str(e).strip().splitlines()[0]}",
                                            results(k) if k > 0 else None) from None
                if p is not None and rec.check_every and k >= rec.check_from and isinstance(loc, Localizer) and (
                        k % rec.check_every == 0):
                    race = _lane_race(index, seq.camera, loc, est, p, t, k, rec,
                                      lambda cfg=configs[name]: Localizer(hd, seq.camera, cfg, index), float(t0))
                    if race is not None:
                        locs[name], races[name] = race
                store(name, k, est, loc.scale, loc.yaw_bias)
                if perception is not None and k not in skipped:
                    run = no_map[name][max(0, k - NO_MAP_WARN_FRAMES + 1):k + 1]
                    if len(run) == NO_MAP_WARN_FRAMES and run.all() and name not in warned:
                        warned.add(name)
                        tqdm.write(f"warning: {name}: frames {k - NO_MAP_WARN_FRAMES + 1}-{k} added no lane "
                                   "border or traffic light (dead reckoning); is the map right for this "
                                   "drive? (counted in metrics.json: frames_without_map)", file=sys.stderr)
    except KeyboardInterrupt:
        raise Interrupted(k, results(k) if k > 0 else None) from None
    return results(N)


def _lane_race(index: MapIndex, camera, loc: Localizer, est, p: PerceptionOutput, t: float, k: int,
               rec: RecoveryConfig, make_localizer, t0: float):
    """One lost-lane check of frame ``k``; when the image fits a pose ``rec.min_shift_m`` or more
    beside the window's ``rec.ratio`` times better, a race: a second pose graph started
    there (the odometry scale and yaw-rate bias kept) runs beside the window's, each scored on the
    images (:class:`StartHypotheses` with ``rec.race``), until one falls ``margin`` behind or
    ``max_s`` have passed (then the window's is kept). Returns (race, its record) or None."""
    chk = check_lane(index, camera, p, est.pose, loc.config, lat_sigma_m=rec.lat_sigma_m,
                     min_shift_m=rec.min_shift_m, ratio=rec.ratio, ground=loc.config.ground_sigma is not None,
                     lane_weight=rec.lane_weight)
    if not chk.disagrees:
        return None
    rival = make_localizer()
    rival.scale, rival.yaw_bias = loc.scale, loc.yaw_bias
    rival.initialize(t, chk.T_world_vehicle, DEFAULT_PRIOR_SIGMA, keep_estimates=True)
    rival.step(t, p, None)
    d = np.linalg.inv(est.pose) @ chk.T_world_vehicle
    off = (round(float(d[0, 3]), 2), round(float(d[1, 3]), 2))   # (along, across) m; not (0, 0): ≥ min_shift_m
    race = StartHypotheses({(0.0, 0.0): loc, off: rival}, index, rec.race, float(t), {(0.0, 0.0): 0.0, off: 0.0},
                          incumbent=(0.0, 0.0))
    return race, {"frame": k, "t": round(t - t0, 3), "reason": (
        f"lane check: the image fits a pose {chk.shift_m:+.2f} m beside the window's {chk.ratio:.1f}x better")}


def write_results(out: Path, seq: Sequence, res: LocalizationResult, extra: dict | None = None) -> dict:
    """trajectory.tum, groundtruth.tum, estimates.csv, metrics.json, errors.png under ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_tum(out / "trajectory.tum", res.timestamps, res.poses)
    sig = np.sqrt(np.clip(np.diagonal(res.covariances, axis1=1, axis2=2), 0, None))
    nan = np.full(len(res.timestamps), np.nan)
    scale = res.odometry_scale if res.odometry_scale is not None else nan
    yaw_bias = res.odometry_yaw_bias if res.odometry_yaw_bias is not None else nan
    rows = ["t,border_points,lights,sigma_roll,sigma_pitch,sigma_yaw,sigma_x,sigma_y,sigma_z,odometry_scale,"
            "odometry_yaw_bias"]
    rows += [f"{float(t):.6f},{a},{b}," + ",".join(f"{v:.6g}" for v in s) + f",{c:.6g},{d:.6g}"
             for t, a, b, s, c, d in zip(res.timestamps, res.border_points, res.lights, sig, scale, yaw_bias)]
    (out / "estimates.csv").write_text("\n".join(rows) + "\n")
    metrics = dict(res.metrics or {})
    n = len(res.timestamps)   # fewer than the sequence's frames when a run stopped early
    if seq.T_world_vehicle is not None:
        T_gt = seq.T_world_vehicle[:n]
        write_tum(out / "groundtruth.tum", seq.timestamps[:n], T_gt)
        steps = np.linalg.norm(np.diff(T_gt[:, :3, 3], axis=0), axis=1)
        dist = np.concatenate([[0], np.cumsum(steps)])
        plot_errors_along(out / "errors.png", dist, {"estimate": errors_along(T_gt, res.poses)},
                          title=f"{seq.root.name}: error along the drive")
    metrics["odometry_emulated"] = res.odometry_emulated
    metrics["skipped_frames"] = [int(k) for k in res.skipped_frames]
    metrics["frames_without_map"] = int(res.frames_without_map)
    metrics["rejected_lights"] = int(res.rejected_lights)
    metrics["reinitialisations"] = [dict(r) for r in res.reinitialisations]
    if res.lane_races:
        metrics["lane_races"] = [dict(r) for r in res.lane_races]
    if res.start_hypotheses is not None:
        metrics["start_hypotheses"] = res.start_hypotheses
    metrics.update(extra or {})
    tmp = out / "metrics.json.tmp"
    tmp.write_text(json.dumps(metrics, indent=2))
    os.replace(tmp, out / "metrics.json")
    return metrics


def oracle_index(seq: Sequence, index: MapIndex, origin: GeoOrigin | None = None) -> MapIndex:
    """The map the oracle's perception sees the painted lines of: the world's true map
    (``groundtruth/map.osm``, which a simulated drive under map-fault conditions has beside its
    outdated ``map.osm``), else the map being localized in."""
    truth = Path(seq.root) / GROUNDTRUTH / "map.osm"
    if not truth.is_file():
        return index
    hd, _ = read_map(truth, origin, seq.map_origin)
    return MapIndex(hd)


@dataclass(frozen=True)
class LocalizeOptions:
    """What ``sparseloc localize`` is asked for (see its ``--help``).

    ``perception``: ``"oracle"`` (the simulator's ground truth, degraded) or a checkpoint path.
    ``origin``: a GeoOrigin for the map's frame (None: the frame rule of
    :func:`sparseloc.maps.choose_map_frame`)."""

    sequence: str | Path
    out: str | Path
    perception: str | Path
    map_path: str | Path | None = None
    origin: GeoOrigin | None = None
    costmap: str = "d+"
    window: int = 10
    backend: str = "default"     # one of backend.BACKENDS: "default" or "paper" (the paper's pose graph)
    use_lights: bool = True
    ground: bool = True
    yaw_bias: bool = False
    skip_bad_frames: bool = False
    seed: int = 0
    check_overlap: bool = True
    init_sigma: tuple[float, float] | None = None       # (m, deg): a GNSS-grade start, found by the global search
    inject_jump: tuple[int, float, float] | None = None  # (frame, dx, dy): an odometry teleport (a test)
    lane_check: bool = False                            # the lost-lane check and re-initialisation


def localize_job(opts: LocalizeOptions, note: Callable[[str], None] = lambda s: None
                 ) -> tuple[LocalizationResult, dict]:
    """The main job: read the drive and its map, localize every frame, write the results.

    ``note`` receives what the user should be told on the way (the map's frame when it falls
    back to the extent centre). Returns the result and the metrics written to ``metrics.json``.

    Raises:
        InputError: bad sequence, map, checkpoint; a drive outside the map; an unusable frame
            (the frames before it are written first, ``stopped_at_frame`` in the metrics).
        LocalizationError: the back end could not go on (the frames before are written).
        Interrupted: Ctrl-C / SIGTERM (the frames done are written, ``interrupted: true``).
    """
    oracle = str(opts.perception) == "oracle"
    if opts.backend not in BACKENDS:
        raise InputError(None, f"--backend must be one of {', '.join(BACKENDS)}, got {opts.backend!r}")
    seq = read_lyft_sequence(opts.sequence)
    mp = opts.map_path or seq.map_path
    if mp is None:
        raise InputError(opts.sequence, "no map.osm in the sequence: pass --map MAP.osm")
    hd, _ = read_map(mp, opts.origin, seq.map_origin, note=note)
    index = MapIndex(hd)
    cfg = LocalizerConfig.for_backend(opts.backend, window=opts.window, costmap=opts.costmap.lower(),
                                      use_lights=opts.use_lights, estimate_yaw_bias=opts.yaw_bias)
    if not opts.ground:
        cfg = dataclasses.replace(cfg, ground_sigma=None)
    perception = (OraclePerception(seq, oracle_index(seq, index, opts.origin), seed=opts.seed) if oracle
                  else NetworkPerception(opts.perception, camera_hw=(seq.camera.height, seq.camera.width)))
    extra = {"costmap": cfg.costmap, "window": opts.window, "perception": "oracle" if oracle else str(opts.perception)}
    if opts.backend != "default":   # metrics.json of the default back end stays as it was
        extra["backend"] = opts.backend
    out = Path(opts.out)
    if opts.init_sigma is not None:
        if not (opts.init_sigma[0] > 0 and opts.init_sigma[1] > 0):
            raise InputError(None, f"--init-sigma must be two positive numbers (m, deg), got {opts.init_sigma}")
        extra["init_sigma"] = list(opts.init_sigma)
    if opts.inject_jump is not None:
        extra["inject_jump"] = list(opts.inject_jump)
    try:
        res = localize_sequence(seq, hd, perception, cfg, seed=opts.seed, index=index,
                                skip_bad_frames=opts.skip_bad_frames, check_overlap=opts.check_overlap,
                                init_noise=None if opts.init_sigma is None else gnss_noise(*opts.init_sigma),
                                search_start=opts.init_sigma is not None,
                                recovery=RecoveryConfig() if opts.lane_check else None,
                                jump=opts.inject_jump)
    except Interrupted as e:
        if e.partial:
            write_results(out, seq, e.partial["estimate"], {**extra, "interrupted": True, "stopped_at_frame": e.frame})
        raise
    except (FrameError, LocalizationError) as e:
        if not e.partial:
            raise
        k = len(e.partial["estimate"].timestamps)
        write_results(out, seq, e.partial["estimate"], {**extra, "stopped_at_frame": k, "error": str(e)})
        hint = ("; rerun with --skip-bad-frames to localize through unusable images by odometry alone"
                if isinstance(e, FrameError) else "")
        msg = f"{e}; stopped at frame {k}, the results of frames 0-{k - 1} are in {out}{hint}"
        raise (InputError(None, msg) if isinstance(e, FrameError) else LocalizationError(msg)) from None
    return res, write_results(out, seq, res, extra)
