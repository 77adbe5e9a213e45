"""Global pose search for one image in front of the local solver.

A local solver (Levenberg–Marquardt on the lane-border cost) converges to the minimum of the
basin it starts in; from a start a metre and several degrees off that is often the wrong one (a
neighbouring lane border, a yaw that lines the borders up with the wrong lines). The search
runs the local solver from the start, and also scores a grid of hypotheses around the start over
the directions one image observes poorly — yaw and lateral offset (longitudinal on request;
pitch without ``ground``) — on a coarse cost map with a wide distance cap, keeps the best few
distinct ones, refines each with the same coarse-to-fine LM stages
(:func:`~sparseloc.backend.localizer.localize_single_frame`) and keeps the one of least
:func:`objective`.

The objective is what the solver minimises, made comparable across poses: each pose is scored
on the map points *it* sees (mean robust cost times the points one image counts as) plus the
start prior. Scoring every pose on one common set — the points the start sees — favours poses
that look where the start looks: at a start 7° off in yaw it preferred yaws farther off still.

Lane borders alike cannot tell two lanes apart; the network's classes can (direct drivable is
the car's own lane). :func:`ego_lane_cost` scores a pose by how little the image calls its own
lanelet's centre line direct and the other lanes' centre lines in view alternative, and
``SearchConfig.lane_weight`` adds it to the ranking (the
start's search and the lane check of ``sparseloc.run`` use it; single images gain nothing from it).

At a junction the map's painted lines end and the image's clearest lines are the edges of the
direct area along the route's connector, whose bounds the map has unpainted: with
``LocalizerConfig.route_bounds`` each pose is also scored on the way ahead that fits best
(:func:`border_fit`, :meth:`MapIndex.ways_ahead`).

With ``ground`` every hypothesis is put on the map's road plane (height above it 0, body axis
along its normal, heading kept), which fixes height, pitch and roll from the map.

Scoring is vectorised: the H hypotheses' projections of the P candidate points are one (H,P,3)
array, the cost map is sampled at all H·P pixels in one call. ``confident`` compares the best
objective with that of a *distinct* refined pose (laterally or in yaw farther than the config's
thresholds): a second basin almost as good means the image cannot tell them apart.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.spatial import cKDTree

from ..costmap import build_costmap
from ..geometry import (
    PinholeCamera,
    as_matrix,
    as_pose3,
    inverse,
    matrices_from_xyz_ypr,
    pose_error,
)
from ..maps import MapIndex
from ..observation import PerceptionOutput
from .factors import cauchy_whiten, lane_border_error
from .localizer import LocalizerConfig, localize_single_frame, subsample
from .occlusion import road_mask

FINE_SIGMA_PX = 4.0   # the fine stage's σ of localize_single_frame


@dataclass(frozen=True)
class SearchConfig:
    """Grid and acceptance of :func:`global_search`.

    The grid spans ±``span_sigma``·σ of the start's uncertainty in each searched direction
    (at least one step each side), with the given steps; ``max_hypotheses`` caps its size (the
    steps grow evenly when the span would need more)."""

    span_sigma: float = 2.5
    yaw_step_deg: float = 1.0
    pitch_step_deg: float = 1.0
    lat_step_m: float = 0.25
    lon_step_m: float = 1.0
    max_hypotheses: int = 6000
    coarse_cap: float = 60.0      # px: distance cap of the scoring cost map
    coarse_sigma: float = 8.0     # px: one standard deviation of the scoring residuals
    refine: int = 4               # best distinct hypotheses refined by LM
    distinct_lat_m: float = 0.5   # hypotheses at least this far apart laterally, or
    distinct_yaw_deg: float = 2.0  # this far in yaw, are distinct
    confident_ratio: float = 1.3  # confident when the second-best distinct cost ≥ ratio × best
    max_points: int = 2000        # candidate map points (each pose scores those it sees)
    coarse_points: int = 600      # of them, for ranking the grid
    search_lon: bool = False      # longitudinal offsets too (one image rarely observes them)
    search_pitch: bool = False    # pitch offsets too, without ground (the LM stages find pitch well)
    lane_weight: float = 0.0      # weight of ego_lane_cost (× the image's effective points) in the ranking


@dataclass(frozen=True)
class SearchResult:
    """Outcome of :func:`global_search`.

    Attributes:
        T_world_vehicle: (4,4) the pose of least final cost.
        cost: its :func:`objective` on the fine cost map.
        covariance: (6,6) [ω, v] Gauss–Newton covariance of the lane-border residuals at the pose
            with the start's prior (right perturbations).
        confident: the runner-up distinct hypothesis costs at least ``confident_ratio`` × ``cost``.
        gap: that ratio (inf when no distinct runner-up was refined).
        hypotheses: number of grid hypotheses scored.
        points: map border points in the common cost.
    """

    T_world_vehicle: np.ndarray
    cost: float
    covariance: np.ndarray
    confident: bool
    gap: float
    hypotheses: int
    points: int


def _axis(sigma: float, span: float, step: float) -> np.ndarray:
    """Evenly spaced offsets over ±span·sigma with about ``step`` spacing (0 always included)."""
    half = max(span * sigma, step)
    n = int(np.ceil(half / step))
    return np.linspace(-n * step, n * step, 2 * n + 1)


def hypothesis_grid(start_sigma: np.ndarray, search: SearchConfig = SearchConfig(),
                    ground: bool = False) -> np.ndarray:
    """(H,6) offsets ``[lon, lat, z, yaw, pitch, roll]`` (m, rad) in the start's vehicle frame.

    ``start_sigma`` (6,) [ω rad (roll, pitch, yaw), v m (lon, lat, z)] as GTSAM orders it.
    Pitch is searched only without ``ground`` (the road plane gives it). The steps are widened
    together when the grid would exceed ``max_hypotheses``.
    """
    s = np.asarray(start_sigma, dtype=float).reshape(6)
    steps = np.array([search.lon_step_m, search.lat_step_m, np.radians(search.yaw_step_deg),
                      np.radians(search.pitch_step_deg)])
    sig = np.array([s[3], s[4], s[2], s[1]])
    use = [search.search_lon, True, True, search.search_pitch and not ground]
    grow = 1.0
    while True:
        axes = [_axis(sg, search.span_sigma, st * grow) if u else np.zeros(1)
                for sg, st, u in zip(sig, steps, use)]
        if np.prod([len(a) for a in axes]) <= search.max_hypotheses:
            break
        grow *= 1.15
    lon, lat, yaw, pitch = (g.ravel() for g in np.meshgrid(*axes, indexing="ij"))
    zero = np.zeros_like(lon)
    return np.stack([lon, lat, zero, yaw, pitch, zero], axis=1)


def hypothesis_poses(T_start, offsets: np.ndarray) -> np.ndarray:
    """(H,4,4) ``T_start · ΔT(offset)`` for (H,6) offsets [lon, lat, z, yaw, pitch, roll]."""
    off = np.asarray(offsets, dtype=float).reshape(-1, 6)
    return as_matrix(T_start)[None] @ matrices_from_xyz_ypr(off[:, :3], off[:, 3:])


def snap_to_plane(T_world_vehicle: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """(H,4,4) poses moved onto the plane ``n·p + d = 0``: body z along ``n``, heading kept
    (the body x axis projected onto the plane), origin at height 0."""
    T = np.array(T_world_vehicle, dtype=float).reshape(-1, 4, 4)
    n = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
    x = T[:, :3, 0] - (T[:, :3, 0] @ n)[:, None] * n
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(np.broadcast_to(n, x.shape), x)
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = x, y, n
    t = T[:, :3, 3]
    T[:, :3, 3] = t - (t @ n + offset)[:, None] * n
    return T


def project_many(points: np.ndarray, T_world_vehicle: np.ndarray, camera: PinholeCamera) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (H,P,2) and depths (H,P) of (P,3) world points for (H,4,4) vehicle poses (the
    same model as :meth:`PinholeCamera.project`, all poses in one pass)."""
    T = np.asarray(T_world_vehicle, dtype=float).reshape(-1, 4, 4)
    T_cw = inverse(camera.T_vehicle_camera.matrix())[None] @ np.linalg.inv(T)   # (H,4,4) camera ← world
    X = np.asarray(points, dtype=float).reshape(-1, 3)
    p = np.matmul(X[None], T_cw[:, :3, :3].transpose(0, 2, 1)) + T_cw[:, None, :3, 3]   # (H,P,3)
    return _pixels(p, camera.K)


def _pixels(p_camera: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (...,2) and depths (...) of camera-frame points (...,3) through the intrinsics K."""
    z = p_camera[..., 2]
    safe = np.where(z > 1e-9, z, 1.0)
    xn, yn = p_camera[..., 0] / safe, p_camera[..., 1] / safe
    uv = np.stack([K[0, 0] * xn + K[0, 1] * yn + K[0, 2], K[1, 1] * yn + K[1, 2]], axis=-1)
    return uv, z


def score_poses(points: np.ndarray, T_world_vehicle: np.ndarray, camera: PinholeCamera, sample, cap: float,
                sigma: float, k: float, min_depth: float = 1.0) -> np.ndarray:
    """(H,) Σ of squared robust (Cauchy) residuals of the border points for each pose: the cost
    :func:`~sparseloc.backend.factors.lane_border_error` gives one pose at a time."""
    uv, z = project_many(points, T_world_vehicle, camera)
    H, P = z.shape
    front = z > min_depth
    uv = np.where(front[..., None], uv, -1e6)
    c, _ = sample(uv.reshape(-1, 2))
    c = np.where(front, c.reshape(H, P), cap)
    r, _ = cauchy_whiten(c / sigma, k)
    return np.sum(r**2, axis=1)


def _distinct(a: np.ndarray, b: np.ndarray, search: SearchConfig) -> bool:
    e = pose_error(a, b)
    return abs(e.lat) >= search.distinct_lat_m or abs(np.degrees(e.yaw)) >= search.distinct_yaw_deg


def _pick_distinct(order: np.ndarray, poses: np.ndarray, n: int, search: SearchConfig) -> list[int]:
    picked: list[int] = []
    for i in order:
        if all(_distinct(poses[i], poses[j], search) for j in picked):
            picked.append(int(i))
            if len(picked) == n:
                break
    return picked


def candidate_points(index: MapIndex, camera: PinholeCamera, T_world_vehicle, radius: float,
                     max_points: int | None = None) -> np.ndarray:
    """(P,3) the map's border points within ``radius`` m (horizontal) of the camera at this pose,
    in index order, evenly subsampled to ``max_points`` (None: all): the points poses near it
    are scored on (each pose then uses those it sees, :func:`visible_cost`)."""
    near = index.near(camera.T_world_camera(as_matrix(T_world_vehicle))[:2, 3], radius)
    pts = index.points[np.sort(near)]
    return pts if max_points is None else pts[subsample(len(pts), max_points)]


def occlusion_mask(perception: PerceptionOutput, config: LocalizerConfig):
    """The occlusion filter of one image for :func:`objective` (``config.occlusion_px`` from the
    drivable area, :func:`~sparseloc.backend.occlusion.road_mask`); None when it is off (0)."""
    return road_mask(perception, config.occlusion_px) if config.occlusion_px > 0 else None


def visible_cost(points: np.ndarray, T_world_vehicle: np.ndarray, camera: PinholeCamera, cm, sigma: float,
                 k: float, max_range: float, margin: float, min_depth: float = 0.1,
                 road=None) -> tuple[np.ndarray, np.ndarray]:
    """Mean robust (Cauchy) border cost over the points each pose sees, and their number.

    Each of the H poses is scored on *its own* visible subset of the (P,3) candidate points —
    in front of the camera, within ``max_range`` m (horizontal) of it, projecting at least
    ``margin`` px inside the image, and (``road``: a function of pixels (...,2) → bool, e.g.
    :func:`occlusion_mask`) not hidden from the road — the set the local solver uses from that
    pose (:meth:`MapIndex.visible` and the occlusion filter). A common
    set taken from one pose would favour poses that look where that one looks.
    Returns (mean (H,), count (H,)); the mean is NaN where a pose sees no point.
    """
    T = np.asarray(T_world_vehicle, dtype=float).reshape(-1, 4, 4)
    uv, z = project_many(points, T, camera)
    T_wc = T @ camera.T_vehicle_camera.matrix()[None]
    horiz = np.linalg.norm(np.asarray(points, float)[None, :, :2] - T_wc[:, None, :2, 3], axis=-1)
    seen = (z > min_depth) & (horiz <= max_range) & camera.inside(uv.reshape(-1, 2), margin).reshape(z.shape)
    if road is not None:
        seen &= road(uv)
    c, _ = cm.sample(np.where(seen[..., None], uv, -1e6).reshape(-1, 2))
    r, _ = cauchy_whiten(c.reshape(seen.shape) / sigma, k)
    n = seen.sum(axis=1)
    total = np.sum(np.where(seen, r**2, 0.0), axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, total / np.maximum(n, 1), np.nan), n


def border_fit(points: np.ndarray, T_world_vehicle: np.ndarray, camera: PinholeCamera, cm, sigma: float,
               config: LocalizerConfig, road=None, index: MapIndex | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`visible_cost` of the (P,3) border points for (H,4,4) poses and, with ``index`` and
    ``config.route_bounds``, of the unpainted bounds of the way ahead too
    (:meth:`MapIndex.ways_ahead` of the lanelet each pose stands in): per pose the way in view of
    least mean cost over its points and the border points together (even where that is more
    than the border points' alone: the image shows the route's way), as
    :func:`~sparseloc.backend.ways.best_way` chooses it for one pose. Returns (mean
    (H,), count (H,)), the mean NaN where a pose sees no point."""
    T = np.asarray(T_world_vehicle, dtype=float).reshape(-1, 4, 4)
    args = (camera, cm, sigma, config.lane_cauchy_k, config.border_range, config.image_margin)
    mean, n = visible_cost(points, T, *args, road=road)
    if index is None or not config.route_bounds:
        return mean, n
    total = np.where(n > 0, mean, 0.0) * n
    lanes = index.lanelets_at(T)
    for lane in np.unique(lanes[lanes >= 0]):
        sel = np.flatnonzero(lanes == lane)
        best_mean, best_n = np.full(len(sel), np.inf), n[sel]
        for P in index.ways_ahead(int(lane)):
            m, k = visible_cost(P, T[sel], *args, road=road)
            cand = (total[sel] + np.where(k > 0, m, 0.0) * k) / np.maximum(n[sel] + k, 1)
            better = (k > 0) & (cand < best_mean)
            best_mean, best_n = np.where(better, cand, best_mean), np.where(better, n[sel] + k, best_n)
        seen = np.isfinite(best_mean)           # a way in view must fit: the image shows the route's
        mean[sel], n[sel] = np.where(seen, best_mean, mean[sel]), best_n
    return mean, n


def _lanes_ahead(index: MapIndex, lane: int, depth: int = 2) -> set[int]:
    """``lane`` and the lanelets that continue it, ``depth`` steps on (:attr:`MapIndex.lane_successors`)."""
    out, frontier = {lane}, {lane}
    for _ in range(depth):
        frontier = {b for a in frontier for b in index.lane_successors[a]} - out
        out |= frontier
    return out


def _mean_on_pixels(P: np.ndarray, T: np.ndarray, camera: PinholeCamera, plane: np.ndarray,
                    ahead: tuple[float, float], max_side: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean of ``plane`` (h,w) at the pixels of the (P,2) map points put on each pose's road
    plane (height 0 in its frame; T (S,4,4)), those ``ahead`` m in front and at most ``max_side``
    m aside; and their number (S,)."""
    R_cv, t_cv = camera.camera_from_vehicle
    h, w = plane.shape
    rel = P[None] - T[:, None, :2, 3]                                      # (S,P,2)
    pv = np.zeros(rel.shape[:2] + (3,))                                    # on the pose's road plane (z 0)
    pv[..., :2] = rel @ T[:, :2, :2]                                       # world offsets in the vehicle frame
    uv, z = _pixels(pv @ R_cv.T + t_cv, camera.K)
    ui, vi = np.round(uv[..., 0]).astype(np.int64), np.round(uv[..., 1]).astype(np.int64)
    seen = ((pv[..., 0] >= ahead[0]) & (pv[..., 0] <= ahead[1]) & (np.abs(pv[..., 1]) <= max_side) & (z > 0.1)
            & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h))
    v = plane[np.clip(vi, 0, h - 1), np.clip(ui, 0, w - 1)]
    n = seen.sum(axis=1)
    return np.sum(np.where(seen, v, 0.0), axis=1) / np.maximum(n, 1), n


def ego_lane_cost(index: MapIndex, T_world_vehicle: np.ndarray, camera: PinholeCamera, probs: np.ndarray,
                  ahead: tuple[float, float] = (3.0, 25.0), min_points: int = 3, max_side: float = 6.0
                  ) -> np.ndarray:
    """(H,) how badly the image's drivable classes fit the lanes each pose puts around it, 0–1.

    Its own lanelet (:meth:`MapIndex.lanelets_at`) should be "direct drivable": the mean of
    1 − P(direct) at the pixels of its centre line; every other lanelet in view "alternative":
    the mean of 1 − P(alternative) on their centre lines, leaving out the lanelets that continue
    its own (a junction's branches: which of them is direct depends on the label) and their
    points that lie within 2 m of those. The cost is the mean of the two (the first alone where
    fewer than ``min_points`` points of other lanes are in view; 0.5 for the first where its own
    line shows fewer). Points are put on the pose's road plane (height 0 in its frame), ``ahead``
    m in front and at most ``max_side`` m aside. Every pose centred in a lane sees its own line
    straight ahead, where the image's own lane is: the neighbours tell the lanes apart — a pose
    one lane over puts the lane beside it on the kerb or on the car's own lane. 1 where the pose
    stands in no lanelet heading its way (off the road, or against the traffic).

    ``probs``: (3,h,w) P(direct), P(alternative), P(background) (``PerceptionOutput.probs``).
    """
    T = np.asarray(T_world_vehicle, dtype=float).reshape(-1, 4, 4)
    lanes = index.lanelets_at(T)
    out = np.ones(len(T))
    points, _, _, tree = index.lane_centres
    ids = index.lane_centre_ids
    for lane in np.unique(lanes[lanes >= 0]):
        sel = np.flatnonzero(lanes == lane)
        Tw = T[sel]
        own, n_own = _mean_on_pixels(points[ids == lane], Tw, camera, probs[0], ahead, max_side)
        cost = np.where(n_own >= min_points, 1.0 - own, 0.5)
        reach = _lanes_ahead(index, int(lane))
        centre = Tw[:, :2, 3].mean(axis=0)
        radius = ahead[1] + max_side + float(np.max(np.linalg.norm(Tw[:, :2, 3] - centre, axis=1)))
        near = np.asarray(tree.query_ball_point(centre, radius), dtype=np.int64)
        mine = np.isin(ids, list(reach))
        others = near[~mine[near]]
        if len(others):
            d, _ = cKDTree(points[mine]).query(points[others], distance_upper_bound=2.0)
            others = others[~np.isfinite(d)]
        alt, n_alt = _mean_on_pixels(points[others], Tw, camera, probs[1], ahead, max_side)
        out[sel] = np.where(n_alt >= min_points, 0.5 * (cost + 1.0 - alt), cost)
    return out


def lane_term(index: MapIndex, T_world_vehicle: np.ndarray, camera: PinholeCamera, perception: PerceptionOutput,
              config: LocalizerConfig, weight: float) -> np.ndarray:
    """(H,) ``weight`` × the image's effective points × :func:`ego_lane_cost` (0 when ``weight`` is 0):
    the ego-lane evidence on the scale of :func:`objective`'s border term."""
    T = np.asarray(T_world_vehicle, dtype=float).reshape(-1, 4, 4)
    if not weight:
        return np.zeros(len(T))
    return weight * config.single_frame_effective_points * ego_lane_cost(index, T, camera, perception.probs)


def objective(points: np.ndarray, T_world_vehicle: np.ndarray, camera: PinholeCamera, cm, T_start,
              start_sigma: np.ndarray, config: LocalizerConfig, sigma: float, min_points: int = 5,
              prior_weight: float = 1.0, road=None, index: MapIndex | None = None) -> np.ndarray:
    """(H,) what the single-frame solver minimises, comparable across poses: the mean border
    cost of :func:`visible_cost` over each pose's own points, times the points the solver lets
    one image count as (``config.single_frame_effective_points``), plus the start prior's
    squared Mahalanobis distance (GTSAM's ``Logmap(T_start⁻¹·T)`` whitened by ``start_sigma``).
    Poses that see fewer than ``min_points`` points get inf; ``prior_weight`` scales the prior
    term (below 1: the image has the larger say); ``road``: :func:`occlusion_mask` of the image
    (points it hides from a pose do not count for that pose); ``index``: the map, for the
    unpainted bounds of the way ahead (:func:`border_fit`; without it the border points alone)."""
    T = np.asarray(T_world_vehicle, dtype=float).reshape(-1, 4, 4)
    mean, n = border_fit(points, T, camera, cm, sigma, config, road=road, index=index)
    P0 = as_pose3(T_start)
    sig = np.maximum(np.asarray(start_sigma, dtype=float).reshape(6), 1e-9)
    prior = np.array([np.sum((gtsam.Pose3.Logmap(P0.between(as_pose3(t))) / sig) ** 2) for t in T])
    total = config.single_frame_effective_points * mean + prior_weight * prior
    return np.where(n >= min_points, total, np.inf)


def global_search(index: MapIndex, camera: PinholeCamera, perception: PerceptionOutput, T_start,
                  start_sigma: np.ndarray, config: LocalizerConfig | None = None,
                  search: SearchConfig | None = None, ground: bool = False,
                  prior_weight: float = 1.0) -> SearchResult:
    """Localize one image from a start pose known to ``start_sigma`` (6,) [ω rad, v m].

    Steps: the local solver from ``T_start``; hypotheses on :func:`hypothesis_grid` around the
    start (on the road plane with ``ground``), ranked by :func:`objective` on the
    ``config.costmap`` cost map with the wide ``coarse_cap``; the best ``refine`` distinct ones
    refined by :func:`localize_single_frame` (prior ``start_sigma`` at the start); the local
    solution and the refined ones compared by :func:`objective` on the fine cost map over the
    border points the start sees.

    Returns a :class:`SearchResult`; with no visible map point the start itself, cost NaN and
    ``confident`` False.
    """
    config = config or LocalizerConfig()
    search = search or SearchConfig()
    T0 = as_matrix(T_start)
    sigma6 = np.asarray(start_sigma, dtype=float).reshape(6)
    reach = search.span_sigma * float(max(sigma6[3], sigma6[4])) + 2.0
    pts = candidate_points(index, camera, T0, config.border_range + reach, search.max_points)
    if not len(pts):
        return SearchResult(T0, float("nan"), np.diag(sigma6**2), False, float("nan"), 0, 0)

    T_local, _, _ = localize_single_frame(index, camera, perception, T0, config, prior_sigma=sigma6,
                                          ground=ground)
    poses = hypothesis_poses(T0, hypothesis_grid(sigma6, search, ground))
    if ground:
        plane = index.ground_plane(T0[:2, 3], config.ground_radius)
        if plane is not None:
            poses = snap_to_plane(poses, *plane)
    coarse = build_costmap(perception, config.costmap,
                           dataclasses.replace(config.costmap_config, cap=search.coarse_cap))
    few = pts[subsample(len(pts), search.coarse_points)]
    road = occlusion_mask(perception, config)
    scores = objective(few, poses, camera, coarse, T0, sigma6, config, search.coarse_sigma,
                       prior_weight=prior_weight, road=road, index=index)
    scores = scores + lane_term(index, poses, camera, perception, config, search.lane_weight)
    picked = _pick_distinct(np.argsort(scores, kind="stable"), poses, search.refine, search)

    refined = [T_local]
    for i in picked:
        T, _, _ = localize_single_frame(index, camera, perception, poses[i], config, prior_sigma=sigma6,
                                        ground=ground)
        refined.append(T)
    fine = build_costmap(perception, config.costmap, config.costmap_config)
    costs = objective(pts, np.stack(refined), camera, fine, T0, sigma6, config, FINE_SIGMA_PX,
                      prior_weight=prior_weight, road=road, index=index)
    costs = costs + lane_term(index, np.stack(refined), camera, perception, config, search.lane_weight)
    order = np.argsort(costs, kind="stable")
    best = int(order[0])
    if not np.isfinite(costs[best]):       # no pose sees enough points: the local solution, not confident
        cov = _covariance(T_local, pts, camera, fine, config, sigma6)
        return SearchResult(T_local, float("nan"), cov, False, float("nan"), len(poses), len(pts))
    rivals = [costs[j] for j in order[1:] if _distinct(refined[best], refined[j], search)]
    gap = (rivals[0] / max(costs[best], 1e-9)) if rivals else float("inf")
    cov = _covariance(refined[best], pts, camera, fine, config, sigma6)
    return SearchResult(refined[best], float(costs[best]), cov, bool(gap >= search.confident_ratio), float(gap),
                        len(poses), len(pts))


@dataclass(frozen=True)
class LaneCheck:
    """Outcome of :func:`check_lane`: ``disagrees`` when the search found a pose at least
    ``min_shift_m`` beside the window's that explains the image ``ratio`` times better."""

    disagrees: bool
    T_world_vehicle: np.ndarray     # the search's pose (4,4)
    shift_m: float                  # its lateral offset from the window's pose
    ratio: float                    # objective at the window's pose / at the search's


def check_lane(index: MapIndex, camera: PinholeCamera, perception: PerceptionOutput, T_window,
               config: LocalizerConfig | None = None, lat_sigma_m: float = 1.8, yaw_sigma_deg: float = 1.0,
               min_shift_m: float = 1.0, ratio: float = 1.5, ground: bool = True,
               prior_weight: float = 0.1, lane_weight: float = 0.0) -> LaneCheck:
    """Does the image say the car is in another lane than the pose graph's ``T_window``?

    A :func:`global_search` around ``T_window`` over ±2.5·``lat_sigma_m`` laterally (wide enough
    for a neighbouring lane) and ±2.5·``yaw_sigma_deg`` (on the road plane with ``ground``); the
    window's pose and the search's compared by :func:`objective` with the prior at
    ``prior_weight`` (the question is what the image says: at full weight a wide prior still
    outweighed an image that fitted the true lane 25 times better per point, 4 m away).
    ``lane_weight``: :func:`lane_term` in the search and in the comparison (0: borders only)."""
    config = config or LocalizerConfig()
    T = as_matrix(T_window)
    sigma = np.array([np.radians(0.5), np.radians(0.5), np.radians(yaw_sigma_deg), 0.5, lat_sigma_m, 0.1])
    res = global_search(index, camera, perception, T, sigma, config,
                        SearchConfig(refine=4, lane_weight=lane_weight), ground=ground, prior_weight=prior_weight)
    if not np.isfinite(res.cost):
        return LaneCheck(False, T, 0.0, float("nan"))
    T_alt = res.T_world_vehicle
    fine = build_costmap(perception, config.costmap, config.costmap_config)
    pts = candidate_points(index, camera, T, config.border_range + 2.5 * lat_sigma_m + 2.0, SearchConfig().max_points)
    both = np.stack([T, T_alt])
    here, there = (objective(pts, both, camera, fine, T, sigma, config, FINE_SIGMA_PX, prior_weight=prior_weight,
                             road=occlusion_mask(perception, config), index=index)
                   + lane_term(index, both, camera, perception, config, lane_weight))
    shift = float(pose_error(T, T_alt).lat)
    if not (np.isfinite(here) and np.isfinite(there)):     # too few points seen to compare
        return LaneCheck(False, T_alt, shift, float("nan"))
    r = float(here / max(there, 1e-9))
    return LaneCheck(bool(abs(shift) >= min_shift_m and r >= ratio), T_alt, shift, r)


def _covariance(T: np.ndarray, pts: np.ndarray, camera: PinholeCamera, cm, config: LocalizerConfig,
                prior_sigma: np.ndarray) -> np.ndarray:
    """(6,6) (JᵀJ + Σ_prior⁻¹)⁻¹ of the fine stage's whitened residuals at ``T``."""
    weight = float(min(1.0, np.sqrt(config.single_frame_effective_points / max(len(pts), 1))))
    _, J = lane_border_error(as_pose3(T), pts, camera, cm, cm.cap, FINE_SIGMA_PX, config.lane_cauchy_k,
                             jacobian=True, weight=weight)
    info = J.T @ J + np.diag(1.0 / np.maximum(prior_sigma, 1e-9) ** 2)
    return np.linalg.inv(info)


__all__ = ["LaneCheck", "SearchConfig", "SearchResult", "check_lane", "global_search", "hypothesis_grid",
           "hypothesis_poses", "objective", "occlusion_mask", "ego_lane_cost", "lane_term",
           "candidate_points", "project_many", "score_poses", "snap_to_plane", "visible_cost"]
