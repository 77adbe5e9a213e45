"""Streaming localizer: a sliding-window pose graph over the last N frames (Petek et al. 2022, §5).

Each frame adds its pose, the odometry ``BetweenFactorPose3`` from the previous pose, one
lane-border factor (cost map at the projections of the visible map border points), one factor
per associated traffic light and (beyond the paper; ``ground_sigma=None`` turns it off) one
road-surface factor holding the body on the plane of the nearby map borders; GTSAM's
incremental fixed-lag smoother keeps the last N poses and marginalises older ones. The newest
pose comes out with its 6×6 marginal covariance.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from ..costmap import CostMapConfig, build_costmap
from ..geometry import PinholeCamera, as_matrix, as_pose3
from ..maps import HdMap, MapIndex
from ..matching import LightMatcher, MatcherConfig
from ..observation import PerceptionOutput
from .factors import (
    corrected_odometry,
    ground_factor,
    lane_border_error,
    lane_border_factor,
    light_factor,
    odometry_factor,
    wheel_odometry_factor,
)
from .occlusion import on_road
from .ways import best_way, in_view

# Standard deviations of a prior pose as a GNSS receiver gives it: [roll, pitch, yaw] rad, [x, y, z] m.
DEFAULT_PRIOR_SIGMA = np.array([np.radians(1.0), np.radians(1.0), np.radians(3.0), 1.0, 1.0, 0.3])


def X(i: int) -> int:
    return gtsam.symbol("x", i)


S = gtsam.symbol("s", 0)   # the wheel-odometry scale
B = gtsam.symbol("b", 0)   # the wheel-odometry yaw-rate bias (rad/s)


@dataclass(frozen=True)
class LocalizerConfig:
    """Back-end knobs. The defaults were chosen by measurement on the tuning drives; why each
    value is what it is: docs/backend.md ("Why the defaults")."""

    window: int = 10                 # poses in the sliding window
    costmap: str = "d+"              # "d+" (from the uncertainty) or "d" (arg-max borders)
    costmap_config: CostMapConfig = field(default_factory=CostMapConfig)
    lane_sigma_px: float = 8.0       # cost (px) of one standard deviation (pose graph)
    lane_cauchy_k: float = 3.0       # Cauchy scale, in standard deviations
    max_points: int = 300            # border points per frame (evenly subsampled)
    border_range: float = 45.0       # m: map border points farther from the camera are not used
    image_margin: float = 10.0       # px: border points must project this far inside the image
    occlusion_px: float = 10.0       # px: border points projecting farther than this from any
                                     # drivable pixel are dropped (something hides the road there)
    effective_points: float | None = 2.0   # the frame's border points count as this many
                                     # independent ones (each residual weighs sqrt(this / M));
                                     # None: every point is a full term (the paper)
    single_frame_effective_points: float = 10.0   # the same for one image alone (Table I)
    light_range: float = 80.0        # m: lights farther away are not used
    light_cauchy_k: float = 3.0      # Cauchy scale of a light's reprojection residual
    light_gate_chi2: float | None = 13.8   # innovation gate of each associated light (squared
                                     # Mahalanobis distance, χ² 2 dof 99.9 %); None = off
    light_gate_map_sigma: float = 0.3      # m: position error of a mapped light in the gate
    light_gate_floor_px: float = 3.0       # px: the gate's smallest standard deviation
    light_max_rejections: int = 3          # a light refused this many times in a row is not used again
    matcher: MatcherConfig = field(default_factory=MatcherConfig)
    use_lights: bool = True
    iterations: int = 1              # smoother updates per frame
    relinearize_threshold: float = 0.005
    odometry_sigma: tuple[float, ...] | None = None   # per step [ω (3) rad, v (3) m]; None: from the data
    estimate_scale: bool = True      # estimate the wheel-odometry scale (tyre radius) online
    scale_prior_sigma: float = 0.01  # prior on that scale around 1 (docs/backend.md, "The odometry scale's prior")
    estimate_yaw_bias: bool = False  # estimate the odometry's yaw-rate bias (rad/s) online
    yaw_bias_prior_sigma: float = float(np.radians(0.1))   # prior on it around 0, rad/s
    missing_odometry_sigma: tuple[float, ...] = (0.05, 0.05, 0.3, 5.0, 2.0, 0.5)   # a step without odometry
    ground_sigma: tuple[float, float, float] | None = (np.radians(0.6), np.radians(0.6), 0.05)
                                     # road-surface factor: [pitch rad, roll rad, height m] of the
                                     # body relative to the road plane of the map borders within
                                     # ground_radius; None = off
    ground_radius: float = 12.0      # m
    route_bounds: bool = True        # single images and searches also fit the unpainted bounds of
                                     # the way ahead that fits best (MapIndex.ways_ahead), which the
                                     # image shows as edges of the direct drivable area

    @classmethod
    def default(cls, **changes) -> LocalizerConfig:
        """The default back end (``localize --backend default``): the paper's pose graph with
        the additions of :data:`ADDITIONS`, each measured on the tuning drives. ``changes``:
        fields to set on top."""
        return dataclasses.replace(cls(), **changes)

    @classmethod
    def paper(cls, **changes) -> LocalizerConfig:
        """The pose graph as the paper describes it (``localize --backend paper``): the default
        with every one of :data:`ADDITIONS` taken out, nothing else changed. Why each value is
        the paper's: docs/backend.md, "The paper configuration". ``changes``: fields to set on
        top (e.g. ``costmap="d"`` for the paper's D baseline)."""
        return dataclasses.replace(cls().without(*ADDITIONS), **changes)

    @classmethod
    def for_backend(cls, name: str, **changes) -> LocalizerConfig:
        """The configuration of back end ``name`` (one of :data:`BACKENDS`)."""
        if name not in BACKENDS:
            raise ValueError(f"unknown back end {name!r}; choose one of {', '.join(BACKENDS)}")
        return cls.paper(**changes) if name == "paper" else cls.default(**changes)

    def without(self, *additions: str) -> LocalizerConfig:
        """This configuration with the named :data:`ADDITIONS` taken out (their paper values)."""
        return _set_fields(self, _addition_changes(additions))

    def with_additions(self, *additions: str) -> LocalizerConfig:
        """This configuration with the named :data:`ADDITIONS` put in (the default's values of
        their fields): ``LocalizerConfig.paper().with_additions("road-surface")`` is the paper's
        pose graph plus the road-surface factor."""
        return _set_fields(self, _values_of(LocalizerConfig(), _addition_changes(additions)))

    def additions(self) -> tuple[str, ...]:
        """Names of the :data:`ADDITIONS` this configuration has (all for the default, none for
        the paper's)."""
        return tuple(name for name, changes in ADDITIONS.items() if _values_of(self, changes) != changes)

    def __post_init__(self) -> None:
        if self.effective_points is not None and not self.effective_points > 0:
            raise ValueError(f"effective_points must be positive or None, got {self.effective_points}")
        if self.window < 2:
            raise ValueError(f"window must hold at least 2 poses, got {self.window}")
        if self.costmap not in ("d", "d+"):
            raise ValueError(f"unknown cost map {self.costmap!r}; choose 'd' or 'd+'")
        if self.ground_sigma is not None and (len(self.ground_sigma) != 3
                                              or not all(float(s) > 0 for s in self.ground_sigma)):
            raise ValueError(f"ground_sigma must be 3 positive numbers or None, got {self.ground_sigma}")


@dataclass(frozen=True)
class PoseEstimate:
    """The newest pose of the window.

    Attributes:
        timestamp: s. pose: (4,4) ``T_world_vehicle``. covariance: (6,6) marginal covariance in
        GTSAM's tangent order [ω, v] (rad, m), in the vehicle frame.
        border_points: lane-border points used this frame. lights: traffic lights associated.
        cost: final whitened squared error of this frame's perception factors.
        rejected_lights: associated lights refused by the innovation gate this frame.
    """

    timestamp: float
    pose: np.ndarray
    covariance: np.ndarray
    border_points: int
    lights: int
    cost: float
    rejected_lights: int = 0


BACKENDS = ("default", "paper")

# What the default back end adds to the paper's pose graph, by name: the field values that take
# each addition out (the paper's; a nested dict sets fields of a nested config). The reasons, and
# why each value is the paper's: docs/backend.md ("Why the defaults", "The paper configuration").
# LocalizerConfig.paper() takes all of them out; an ablation row takes out one
# (LocalizerConfig.default().without(name)) or puts one back (.paper().with_additions(name)).
ADDITIONS: dict[str, dict] = {
    "road-surface": {"ground_sigma": None},            # road-surface factor (not in the paper)
    "odometry-scale": {"estimate_scale": False},       # online wheel-odometry scale
    "occlusion-filter": {"occlusion_px": 0.0},         # border points off the drivable area dropped
    "light-range-80m": {"light_range": 50.0,           # lights to 80 m; the paper's detections
                        "matcher": {"max_range": 50.0}},   # reach ~50 m
    "light-gate": {"light_gate_chi2": None},           # innovation gate on associated lights
    "border-weights": {"effective_points": None},      # border points weighed as 2 independent ones
    "cauchy-3sigma": {"lane_cauchy_k": 1.0,            # Cauchy scale 3 sigma; the paper's
                      "light_cauchy_k": 1.0},          # rho(x) = log(1 + x) is 1 sigma
    "route-bounds": {"route_bounds": False},           # single images fit the way ahead's unpainted bounds
    "distance-only-costmap": {"costmap_config": {"combine": "dist_plus_prob"}},
                                                       # D+ without the probability weighting
}


def _addition_changes(names) -> dict:
    """The merged field changes of the named additions (ValueError for an unknown name)."""
    unknown = [n for n in names if n not in ADDITIONS]
    if unknown:
        raise ValueError(f"unknown back-end addition(s) {', '.join(map(repr, unknown))}; "
                         f"choose from {', '.join(ADDITIONS)}")
    out: dict = {}
    for n in names:
        for key, value in ADDITIONS[n].items():
            out[key] = {**out.get(key, {}), **value} if isinstance(value, dict) else value
    return out


def _set_fields(obj, changes: dict):
    """``obj`` (a frozen dataclass) with ``changes`` applied, nested dicts into nested dataclasses."""
    return dataclasses.replace(obj, **{k: _set_fields(getattr(obj, k), v) if isinstance(v, dict) else v
                                       for k, v in changes.items()})


def _values_of(obj, changes: dict) -> dict:
    """The current values in ``obj`` of the fields ``changes`` names (same nesting)."""
    return {k: _values_of(getattr(obj, k), v) if isinstance(v, dict) else getattr(obj, k)
            for k, v in changes.items()}


def point_weight(cfg: LocalizerConfig, n_points: int) -> float:
    """Weight on each point's robust residual so that M correlated points count as
    ``effective_points`` independent ones (never more than 1; 1 when it is None)."""
    if cfg.effective_points is None:
        return 1.0
    return float(min(1.0, np.sqrt(cfg.effective_points / max(n_points, 1))))


def subsample(n: int, k: int) -> np.ndarray:
    """Indices of at most k of n items, evenly spread (deterministic)."""
    if n <= k:
        return np.arange(n)
    return np.round(np.linspace(0, n - 1, k)).astype(int)


class Localizer:
    """Sliding-window localization in a sparse HD map.

    Args:
        hd: the map. camera: the camera the perception runs on (its image size must match the
        perception outputs). config: back-end knobs. index: a prebuilt MapIndex (optional).
    """

    def __init__(self, hd: HdMap, camera: PinholeCamera, config: LocalizerConfig = LocalizerConfig(),
                 index: MapIndex | None = None):
        self.map = hd
        self.camera = camera
        self.config = config
        self.index = index or MapIndex(hd)
        self.matcher = LightMatcher(config.matcher)
        self._k = -1
        self._smoother = None
        self._last_pose: gtsam.Pose3 | None = None
        # seconds spent per stage of step() (road plane, map query, occlusion filter, cost map,
        # lights, smoother update, covariance and cost), summed over steps: set to {} to keep
        self.timings: dict[str, float] | None = None

    # -- set-up -------------------------------------------------------------------------------
    def initialize(self, timestamp: float, T_world_vehicle, sigma: np.ndarray = DEFAULT_PRIOR_SIGMA,
                   keep_estimates: bool = False) -> None:
        """Start from a prior pose (e.g. from GNSS) with per-axis sigmas [ω (3) rad, v (3) m].

        ``keep_estimates``: a re-initialisation during a drive — the odometry scale and yaw-rate
        bias learnt so far are kept (as the starting values beside their priors)."""
        T = as_matrix(T_world_vehicle)
        if not np.all(np.isfinite(T)):
            raise ValueError("prior pose is not finite")
        sigma = np.asarray(sigma, dtype=float)
        if sigma.shape != (6,) or not np.all(sigma > 0):
            raise ValueError(f"prior sigma must be 6 positive numbers, got {sigma}")
        self._smoother = self._new_smoother()
        self.matcher.reset()
        self._k = -1
        self._cov = np.diag(sigma**2)   # covariance of the newest pose (its tangent space)
        self._strikes: dict[int, int] = {}   # light id -> innovation-gate rejections
        self.restarts = 0               # times the smoother was restarted (a singular window)
        self._prior = (as_pose3(T), sigma)
        self._last_pose = as_pose3(T)
        self._pending_first = True
        if not (keep_estimates and hasattr(self, "scale")):
            self.scale = 1.0     # the current estimate of the wheel-odometry scale (1: not estimated)
            self.yaw_bias = 0.0  # ... and of its yaw-rate bias, rad/s (0: not estimated)
        self._last_t: float | None = None

    def _new_smoother(self) -> gtsam.IncrementalFixedLagSmoother:
        """An empty fixed-lag smoother over the last ``window`` poses (iSAM2 inside)."""
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.relinearize_threshold)
        params.relinearizeSkip = 1
        return gtsam.IncrementalFixedLagSmoother(float(self.config.window - 1) + 0.5, params)

    def _tick(self, stage: str, since: float) -> float:
        """Add the time since ``since`` to ``timings[stage]`` (when timings are kept); now."""
        now = time.perf_counter()
        if self.timings is not None:
            self.timings[stage] = self.timings.get(stage, 0.0) + now - since
        return now

    @property
    def initialized(self) -> bool:
        return self._smoother is not None

    # -- one frame ----------------------------------------------------------------------------
    def step(self, timestamp: float, perception: PerceptionOutput | None,
             odometry: np.ndarray | None, odometry_sigma: np.ndarray | None = None) -> PoseEstimate:
        """Add a frame and return the newest pose.

        Args:
            timestamp: frame time (s).
            perception: the frame's perception (None: odometry only).
            odometry: measured ``T_prev_this`` (4,4) since the previous step (ignored on the first
                step after ``initialize``); None: no measurement (a loose motion prior is used).
            odometry_sigma: (6,) sigmas of this step; default from the config.
        """
        if not self.initialized:
            raise RuntimeError("call initialize() with a prior pose first")
        cfg = self.config
        self._k += 1
        k = self._k
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        odo_f = None
        if self._pending_first:
            guess = self._prior[0]
            P_guess = np.diag(self._prior[1] ** 2)
            graph.add(gtsam.PriorFactorPose3(X(k), guess, gtsam.noiseModel.Diagonal.Sigmas(self._prior[1])))
            self._add_scalar_priors(graph, values, self.scale, self.yaw_bias)
            self._pending_first = False
        else:
            if odometry is not None:
                delta = as_matrix(odometry)
                if delta.shape != (4, 4) or not np.all(np.isfinite(delta)):
                    raise ValueError(f"odometry at t={timestamp:.3f} is not a finite 4x4 pose")
                sig = np.asarray(odometry_sigma if odometry_sigma is not None else
                                 (cfg.odometry_sigma or cfg.missing_odometry_sigma), dtype=float)
            else:
                delta = np.eye(4)
                sig = np.asarray(cfg.missing_odometry_sigma, dtype=float)
            if (cfg.estimate_scale or cfg.estimate_yaw_bias) and odometry is not None:
                dt = float(timestamp - self._last_t) if self._last_t is not None else 0.0
                odo_f = wheel_odometry_factor(X(k - 1), X(k), delta, sig, dt=dt,
                                              key_scale=S if cfg.estimate_scale else None,
                                              key_bias=B if cfg.estimate_yaw_bias else None)
                step = corrected_odometry(delta, self.scale, self.yaw_bias, dt)
            else:
                odo_f = odometry_factor(X(k - 1), X(k), delta, sig)
                step = as_pose3(delta)
            guess = self._last_pose.compose(step)
            Ad = step.inverse().AdjointMap()
            P_guess = Ad @ self._cov @ Ad.T + np.diag(sig**2)
        values.insert(X(k), guess)
        stamps.insert((X(k), float(k)))
        if cfg.estimate_scale:
            stamps.insert((S, float(k)))   # the scale stays in the window
        if cfg.estimate_yaw_bias:
            stamps.insert((B, float(k)))

        t0 = time.perf_counter()
        ground_f = road_surface_factor(self.index, cfg, X(k), guess)
        if ground_f is not None:
            graph.add(ground_f)
        t0 = self._tick("road plane", t0)

        n_pts, n_lights, n_rejected, lane_f, light_fs = 0, 0, 0, None, []
        if perception is not None:
            lane_f, n_pts, light_fs, n_rejected = self._perception_factors(k, guess, perception, P_guess)
            if lane_f is not None:
                graph.add(lane_f)
            for f in light_fs:
                graph.add(f)
            n_lights = len(light_fs)
        frame_graph = gtsam.NonlinearFactorGraph(graph)   # this frame's factors but the odometry
        if odo_f is not None:
            graph.add(odo_f)
        t0 = time.perf_counter()
        try:
            self._smoother.update(graph, values, stamps)
            for _ in range(max(0, cfg.iterations - 1)):
                self._smoother.update()
            est = self._smoother.calculateEstimate()
        except (RuntimeError, IndexError):
            # an under-determined window (GTSAM: indeterminate linear system) or a failed
            # marginalisation: start a new window at the predicted pose, with its predicted
            # covariance as the prior, and go on (dead reckoning while nothing else constrains it)
            est = self._restart(k, guess, P_guess, frame_graph, stamps)
        t0 = self._tick("smoother update", t0)
        T = est.atPose3(X(k))
        try:
            cov = np.asarray(self._smoother.marginalCovariance(X(k)))
        except RuntimeError:
            cov = np.full((6, 6), np.nan)
        cost = 0.0
        for f in ([lane_f] if lane_f is not None else []) + light_fs:
            cost += 2.0 * f.error(est)
        self._last_pose = T
        self._cov = cov if np.all(np.isfinite(cov)) else P_guess
        if cfg.estimate_scale:
            self.scale = float(est.atDouble(S))
        if cfg.estimate_yaw_bias:
            self.yaw_bias = float(est.atDouble(B))
        self._last_t = float(timestamp)
        self._tick("covariance and cost", t0)
        return PoseEstimate(float(timestamp), T.matrix(), cov, n_pts, n_lights, float(cost), n_rejected)

    def _add_scalar_priors(self, graph, values, scale: float, yaw_bias: float) -> None:
        """Insert the odometry scale / yaw-rate bias (those estimated) with their priors."""
        cfg = self.config
        if cfg.estimate_scale:
            values.insert(S, float(scale))
            graph.add(gtsam.PriorFactorDouble(S, 1.0, gtsam.noiseModel.Isotropic.Sigma(1, cfg.scale_prior_sigma)))
        if cfg.estimate_yaw_bias:
            values.insert(B, float(yaw_bias))
            graph.add(gtsam.PriorFactorDouble(B, 0.0, gtsam.noiseModel.Isotropic.Sigma(1, cfg.yaw_bias_prior_sigma)))

    def _restart(self, k: int, guess: gtsam.Pose3, P_guess: np.ndarray, frame_graph, stamps):
        """A new smoother holding X(k) at ``guess`` with prior covariance ``P_guess`` and this
        frame's own factors; returns its estimate."""
        self.restarts += 1
        self._smoother = self._new_smoother()
        P = 0.5 * (P_guess + P_guess.T) + 1e-9 * np.eye(6)
        graph = gtsam.NonlinearFactorGraph(frame_graph)
        graph.add(gtsam.PriorFactorPose3(X(k), guess, gtsam.noiseModel.Gaussian.Covariance(P)))
        fresh = gtsam.Values()
        fresh.insert(X(k), guess)
        self._add_scalar_priors(graph, fresh, self.scale, self.yaw_bias)
        self._smoother.update(graph, fresh, stamps)
        return self._smoother.calculateEstimate()

    def _perception_factors(self, k: int, guess: gtsam.Pose3, perception: PerceptionOutput,
                            P_guess: np.ndarray | None = None):
        cfg = self.config
        w, h = perception.size
        if (w, h) != (self.camera.width, self.camera.height):
            raise ValueError(f"perception is {w}x{h} but the camera is "
                             f"{self.camera.width}x{self.camera.height}")
        t0 = time.perf_counter()
        vis = self.index.visible(guess.matrix(), self.camera, max_range=cfg.border_range,
                                 margin=cfg.image_margin, light_range=cfg.light_range)
        t0 = self._tick("map query", t0)
        lane_f, n_pts = None, 0
        pts, lights = vis.points, vis.lights
        if len(pts) and cfg.occlusion_px > 0:
            pts = pts[on_road(vis.uv, perception, cfg.occlusion_px)]
            t0 = self._tick("occlusion filter", t0)
        if len(pts):
            cm = build_costmap(perception, cfg.costmap, cfg.costmap_config)
            t0 = self._tick("cost map", t0)
            if cm.border_grid.any():
                pts = pts[subsample(len(pts), cfg.max_points)]
                lane_f = lane_border_factor(X(k), pts, self.camera, cm, cm.cap,
                                            cfg.lane_sigma_px, cfg.lane_cauchy_k, point_weight(cfg, len(pts)))
                n_pts = len(pts)
        light_fs, rejected = [], 0
        if cfg.use_lights:   # every frame, so that tracks age and end when lights are passed
            lights = tuple(t for t in lights if self._strikes.get(t.id, 0) < cfg.light_max_rejections)
            assoc = self.matcher.associate(guess.matrix(), self.camera, lights, perception.detections)
            by_id = {t.id: t for t in lights}
            for a in assoc:
                c = by_id[a.light_id].center
                if P_guess is not None and cfg.light_gate_chi2 is not None:
                    d2 = light_innovation(self.camera, guess, P_guess, c, a.center, a.center_var,
                                          cfg.light_gate_map_sigma, cfg.light_gate_floor_px)
                    if not d2 <= cfg.light_gate_chi2:
                        self._strikes[a.light_id] = self._strikes.get(a.light_id, 0) + 1
                        rejected += 1
                        continue
                    self._strikes.pop(a.light_id, None)   # only refusals in a row count
                light_fs.append(light_factor(X(k), c, a.center, a.center_var, self.camera, cfg.light_cauchy_k))
        self._tick("lights", t0)
        return lane_f, n_pts, light_fs, rejected


def light_innovation(camera: PinholeCamera, T: gtsam.Pose3, P: np.ndarray, center_world: np.ndarray,
                     detection_uv: np.ndarray, detection_var: np.ndarray, map_sigma: float = 0.3,
                     floor_px: float = 3.0) -> float:
    """Squared Mahalanobis distance of a detected light centre (2,) from the light's centre (3,)
    projected with the predicted pose ``T`` whose covariance is ``P`` (6,6, tangent [ω, v]).

    Innovation covariance: J P Jᵀ (J = d uv / dξ) + diag(detection variance) + the map's
    position error (``map_sigma`` m at the light's depth, f·σ/depth px) + ``floor_px``². Inf
    when the light is behind the camera.
    """
    uv, depth, J = camera.project_point(center_world, T, jacobian=True)
    if not depth > 0.1:
        return float("inf")
    f = 0.5 * (camera.K[0, 0] + camera.K[1, 1])
    S = (J @ P @ J.T + np.diag(np.asarray(detection_var, dtype=float))
         + ((f * map_sigma / depth) ** 2 + floor_px**2) * np.eye(2))
    nu = np.asarray(detection_uv, dtype=float) - uv
    return float(nu @ np.linalg.solve(S, nu))


def road_surface_factor(index: MapIndex, cfg: LocalizerConfig, key: int, guess: gtsam.Pose3):
    """The road-surface factor on ``key`` from the map's plane around ``guess``; None when
    ``cfg.ground_sigma`` is None or the map has no plane there."""
    if cfg.ground_sigma is None:
        return None
    plane = index.ground_plane(guess.translation()[:2], cfg.ground_radius)
    if plane is None:
        return None
    return ground_factor(key, plane[0], plane[1], np.asarray(cfg.ground_sigma, dtype=float))


def localize_single_frame(hd_index: MapIndex, camera: PinholeCamera, perception: PerceptionOutput,
                          T_init, config: LocalizerConfig = LocalizerConfig(),
                          max_iterations: int = 30,
                          stages: tuple[tuple[float, float], ...] = ((60.0, 8.0), (0.0, 4.0)),
                          prior_sigma: np.ndarray | None = None,
                          ground: bool = False) -> tuple[np.ndarray, float, int]:
    """Relocalize one image with lane borders only (the paper's Table I): no odometry, no lights.

    Coarse to fine: each stage ``(cap px, sigma px)`` (0 = the config's) builds the cost map
    with that cap and optimises from the previous stage's pose; a wide cap first widens the
    basin of convergence, the config's cap then gives the accuracy. The fine stage keeps
    4 px, the σ single images were tuned with (the pose graph's ``lane_sigma_px`` is wider). A very weak prior at the
    initial pose keeps the unobserved direction (longitudinal on a straight road) from drifting;
    ``prior_sigma`` (6,) [ω rad, v m] replaces it when the start's uncertainty is known.
    With ``config.route_bounds`` each stage also fits the unpainted bounds of the way ahead that
    fits best at the start (:func:`~sparseloc.backend.ways.best_way`, on the first stage's cost
    map). The last stage drops the border points the image hides from the pose the earlier ones
    found (the pose graph's occlusion filter, ``config.occlusion_px``; 0: keep all): from the start,
    metres and degrees off, the road projects elsewhere and the filter would drop true borders
    (tuning drive 11, oracle, ±1 m/±7.5°, no road plane: 48 % with no filter, 38.5 % filtering
    every stage, 47 % the last).
    ``ground``: add the road-surface factor of the pose graph (``config.ground_sigma``; nothing
    when it is None), which pins height, pitch and roll to the map's road plane. Table I leaves it
    out (lane borders only, as the paper defines it). On tuning drives 11 / 12 (200 trials per
    row) it raised D at ±1 m/±7.5° from 26 / 28 % to 44 / 42 % and D+ from 22 / 30 % to
    27 / 30 %, and cut the mean z error from about 0.45 m to 0.02 m. The sequence start does not
    use it: aligned with it, drive 12's D+ pose graph ran into a lateral excursion (MAE lat
    0.164 → 0.682 m; drive 11 and the held-out drive unchanged).
    Returns (pose (4,4), final cost, number of border points of the last stage).
    """
    prior = np.array([0.5, 0.5, 0.5, 5.0, 5.0, 5.0]) if prior_sigma is None else np.asarray(prior_sigma, float)
    cfg = config
    T0 = as_pose3(T_init)
    T = T0
    r = np.zeros(0)
    pts = np.zeros((0, 3))
    for stage, (cap, sigma) in enumerate(stages):
        vis = hd_index.visible(T.matrix(), camera, max_range=cfg.border_range, margin=cfg.image_margin)
        if not len(vis.points):
            return T.matrix(), float("nan"), 0
        cm_cfg = dataclasses.replace(cfg.costmap_config, cap=cap) if cap else cfg.costmap_config
        sig = sigma or cfg.lane_sigma_px
        cm = build_costmap(perception, cfg.costmap, cm_cfg)
        pts, uv = vis.points, vis.uv
        if cfg.route_bounds:
            if stage == 0:
                way = best_way(hd_index, camera, T, pts, cm, sig, cfg)
            seen, way_uv = in_view(way, camera, T, cfg)
            pts, uv = np.concatenate([pts, way[seen]]), np.concatenate([uv, way_uv[seen]])
        if cfg.occlusion_px > 0 and stage == len(stages) - 1:
            pts = pts[on_road(uv, perception, cfg.occlusion_px)]
            if not len(pts):
                return T.matrix(), float("nan"), 0
        pts = pts[subsample(len(pts), cfg.max_points)]
        graph = gtsam.NonlinearFactorGraph()
        weight = float(min(1.0, np.sqrt(cfg.single_frame_effective_points / max(len(pts), 1))))
        graph.add(lane_border_factor(X(0), pts, camera, cm, cm.cap, sig, cfg.lane_cauchy_k, weight))
        graph.add(gtsam.PriorFactorPose3(X(0), T0, gtsam.noiseModel.Diagonal.Sigmas(prior)))
        ground_f = road_surface_factor(hd_index, cfg, X(0), T) if ground else None
        if ground_f is not None:
            graph.add(ground_f)
        init = gtsam.Values()
        init.insert(X(0), T)
        # diagonal (Marquardt) damping: the pose directions differ in scale by orders of
        # magnitude, and plain λ·I damping stalls on them
        params = gtsam.LevenbergMarquardtParams.CeresDefaults()
        params.setMaxIterations(max_iterations)
        T = gtsam.LevenbergMarquardtOptimizer(graph, init, params).optimize().atPose3(X(0))
        r, _ = lane_border_error(T, pts, camera, cm, cm.cap, sig, cfg.lane_cauchy_k, weight=weight)
    return T.matrix(), float(np.sum(r**2)), len(pts)


__all__ = ["DEFAULT_PRIOR_SIGMA", "Localizer", "LocalizerConfig", "PoseEstimate", "localize_single_frame"]
