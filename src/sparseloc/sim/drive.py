"""A drive through a world: route over the lane graph with turns and lane changes, a speed
profile that respects curves and stops at red lights, and 6-DoF poses with pitch and roll from
the road and from acceleration and turning."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from ..geometry import matrices_from_xyz_ypr
from .lanegraph import LaneGraph
from .signals import GREEN, YELLOW, SignalPlan
from .world import World

FRONT_OVERHANG = 3.8   # m from the vehicle origin (rear axle, on the ground) to the front bumper


@dataclass(frozen=True)
class DriveConfig:
    """Route and speed-profile knobs."""

    length_m: float = 2600.0
    fps: float = 5.0
    cruise_speed: tuple[float, float] = (10.0, 14.0)   # m/s, drawn per street
    lat_accel: float = 2.0          # m/s², curve speed limit
    accel: float = 1.3              # m/s²
    brake: float = 2.2              # m/s², comfortable
    turn_prob: float = 0.35         # take a turn where going straight is possible
    lane_change_prob: float = 0.25  # per street lanelet that has a neighbour
    pitch_per_accel: float = 0.006  # rad per m/s² (braking dips the nose)
    roll_per_lat_accel: float = 0.006
    start_time: float = 1_600_000_000.0
    dt: float = 0.02                # integration step of the speed profile

    def __post_init__(self) -> None:
        if not (self.length_m > 0 and np.isfinite(self.length_m)):
            raise ValueError(f"drive length must be positive, got {self.length_m} m")
        if not (0 < self.fps <= 30):
            raise ValueError(f"frame rate must be in (0, 30] frames/s, got {self.fps}")


@dataclass(frozen=True)
class Drive:
    """Ground truth of one drive.

    Attributes:
        timestamps: (N,) s.
        poses: (N,4,4) ``T_world_vehicle`` (origin at the rear axle on the ground).
        speed: (N,) m/s; accel: (N,) m/s² (longitudinal); yaw_rate: (N,) rad/s.
        lanelet: (N,) ego lanelet id.
        direct: per frame, the lanelets labelled "direct drivable" (ego lane and the route
            ahead within 60 m).
        route: lanelet ids in driving order.
        path: (P,3) the driven path (0.25 m spacing).
        path_lanelet: (P,) lanelet of each path point.
        distance: (N,) distance along ``path`` of each frame (m).
    """

    timestamps: np.ndarray
    poses: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    yaw_rate: np.ndarray
    lanelet: np.ndarray
    direct: tuple[tuple[int, ...], ...]
    route: tuple[int, ...]
    path: np.ndarray
    path_lanelet: np.ndarray
    distance: np.ndarray

    def __len__(self) -> int:
        return len(self.timestamps)


def _heading(P: np.ndarray) -> np.ndarray:
    d = np.gradient(P[:, :2], axis=0)
    return np.unwrap(np.arctan2(d[:, 1], d[:, 0]))


def is_street(graph: LaneGraph, lid: int) -> bool:
    ll = graph.map.lanelets[lid]
    return graph.map.lines[ll.left].visible or graph.map.lines[ll.right].visible


def plan_route(graph: LaneGraph, length_m: float, rng: np.random.Generator,
               cfg: DriveConfig) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Random route of at least ``length_m``: (P,3) points, (P,) lanelet per point, lanelet ids."""
    starts = [i for i in graph.lanelet_ids if is_street(graph, i)] or graph.lanelet_ids
    if not starts:
        raise ValueError("the map has no road lanelets to drive on")
    cur = int(rng.choice(starts))
    pts, owner, route = [], [], []
    total = 0.0
    guard = 0
    while total < length_m + 150.0:
        guard += 1
        if guard > 20000:
            raise ValueError("could not plan a route of the requested length on this map")
        c = graph.centerline(cur)
        seg_len = float(np.linalg.norm(np.diff(c[:, :2], axis=0), axis=1).sum())
        nbrs = [n for n in (graph.neighbour(cur, "left"), graph.neighbour(cur, "right")) if n]
        if nbrs and seg_len > 45 and is_street(graph, cur) and rng.random() < cfg.lane_change_prob:
            nb = int(rng.choice(nbrs))
            c2 = graph.centerline(nb)
            f = np.linspace(0, 1, max(len(c), 20))
            A = _interp_polyline(c, f)
            B = _interp_polyline(c2, f)
            f0 = rng.uniform(0.15, 0.45)
            f1 = min(0.95, f0 + 30.0 / seg_len)
            w = np.clip((f - f0) / (f1 - f0), 0, 1)
            w = w * w * (3 - 2 * w)
            seg = (1 - w)[:, None] * A + w[:, None] * B
            lab = np.where(w < 0.5, cur, nb)
            route += [cur, nb]
            cur = nb
        else:
            seg, lab = c, np.full(len(c), cur)
            route.append(cur)
        if pts:
            seg, lab = seg[1:], lab[1:]
        pts.append(seg)
        owner.append(lab)
        total += seg_len
        succ = graph.successors(cur)
        if not succ:
            break
        cur = _choose_successor(graph, cur, succ, rng, cfg.turn_prob)
    P = np.concatenate(pts)
    return P, np.concatenate(owner).astype(np.int64), route


def _interp_polyline(P: np.ndarray, f: np.ndarray) -> np.ndarray:
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    t = f * s[-1]
    return np.stack([np.interp(t, s, P[:, k]) for k in range(P.shape[1])], axis=1)


def _choose_successor(graph: LaneGraph, cur: int, succ, rng, turn_prob: float) -> int:
    c = graph.centerline(cur)
    h0 = np.arctan2(*(c[-1, :2] - c[-2, :2])[::-1])
    turns = []
    for s in succ:
        # a connector's total heading change tells straight from turning
        cs = graph.centerline(s)
        nxt = graph.successors(s)
        end = graph.centerline(nxt[0]) if (nxt and not is_street(graph, s)) else cs
        h1 = np.arctan2(*(end[min(3, len(end) - 1), :2] - end[0, :2])[::-1]) if len(end) > 1 else h0
        turns.append(abs((h1 - h0 + np.pi) % (2 * np.pi) - np.pi))
    turns = np.array(turns)
    straight = turns < 0.5
    if straight.any() and (not (~straight).any() or rng.random() >= turn_prob):
        return int(np.array(succ)[straight][rng.integers(straight.sum())])
    cand = np.array(succ)[~straight] if (~straight).any() else np.array(succ)
    return int(cand[rng.integers(len(cand))])


def _stops(graph: LaneGraph, owner: np.ndarray, s: np.ndarray) -> list[tuple[float, int]]:
    """(s of the vehicle origin when stopped, rule id) for each regulated lanelet end."""
    out = []
    change = np.flatnonzero(np.diff(owner) != 0)
    for k in change:
        if int(owner[k + 1]) not in graph.successors(int(owner[k])):
            continue  # a lane change, not the end of the lanelet
        ll = graph.map.lanelets[int(owner[k])]
        for r in ll.regulatory:
            out.append((float(s[k]) - 1.5 - FRONT_OVERHANG, r))
    return out


def simulate_drive(world: World, seed: int = 0, config: DriveConfig | None = None,
                   graph: LaneGraph | None = None, signals: SignalPlan | None = None) -> Drive:
    """Drive ``config.length_m`` metres through ``world``; deterministic for a seed."""
    cfg = config or DriveConfig()
    rng = np.random.default_rng(seed)
    graph = graph or LaneGraph(world.map)
    signals = signals or SignalPlan(world.map, seed=world.seed)
    longest = 0.0
    for _ in range(25):   # dead ends (real maps have them) can cut a route short: try other starts
        P, owner, route = plan_route(graph, cfg.length_m, rng, cfg)
        length = float(np.linalg.norm(np.diff(P[:, :2], axis=0), axis=1).sum())
        if length >= cfg.length_m + 60.0:
            break
        longest = max(longest, length)
    else:
        raise ValueError(f"the map's road network gives routes of at most {max(longest - 60.0, 0.0):.0f} m "
                         f"without a dead end; ask for a shorter drive than {cfg.length_m:.0f} m")

    # resample at 0.25 m and smooth (centre lines are polylines with corners)
    seg = np.linalg.norm(np.diff(P[:, :2], axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    P, owner = P[keep], owner[keep]
    s_raw = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(P[:, :2], axis=0), axis=1))])
    s = np.arange(0, s_raw[-1], 0.25)
    xy = np.stack([np.interp(s, s_raw, P[:, k]) for k in range(2)], axis=1)
    own = owner[np.clip(np.searchsorted(s_raw, s, side="right") - 1, 0, len(owner) - 1)]
    xy = gaussian_filter1d(xy, 6.0, axis=0, mode="nearest")
    psi = _heading(xy)
    kappa = gaussian_filter1d(np.gradient(psi, 0.25), 4.0)

    # speed limit along the path: cruise per lanelet, curves, then accel/brake feasibility
    cruise = {lid: rng.uniform(*cfg.cruise_speed) for lid in np.unique(own)}
    v_lim = np.array([cruise[i] for i in own])
    v_lim = np.minimum(v_lim, np.sqrt(cfg.lat_accel / np.maximum(np.abs(kappa), 1e-6)))
    ds = 0.25
    for i in range(len(v_lim) - 2, -1, -1):
        v_lim[i] = min(v_lim[i], np.sqrt(v_lim[i + 1] ** 2 + 2 * cfg.brake * ds))
    for i in range(1, len(v_lim)):
        v_lim[i] = min(v_lim[i], np.sqrt(v_lim[i - 1] ** 2 + 2 * cfg.accel * ds))

    stops = sorted(_stops(graph, own, s))
    t, pos, v = 0.0, 0.0, float(min(v_lim[0], 8.0))
    T, S, V, A = [0.0], [0.0], [v], [0.0]
    end = min(cfg.length_m, s[-1] - 60.0)
    si = 0
    max_steps = int(3600 / cfg.dt)
    for _ in range(max_steps):
        if pos >= end:
            break
        vt = float(np.interp(pos, s, v_lim))
        while si < len(stops) and stops[si][0] < pos - 2.0:
            si += 1
        for s_stop, rule in stops[si:si + 3]:
            d = s_stop - pos
            if d > 80:
                break
            state = signals.rule_state(rule, cfg.start_time + t) if rule in signals.cycles else GREEN
            if state == GREEN or d < -2.0:
                continue
            if state == YELLOW and v * v / (2 * max(d, 0.1)) > 3.0:
                continue  # too close to stop for a yellow: go
            vt = min(vt, np.sqrt(2 * cfg.brake * max(d - 1.0, 0.0)))
            break
        a = float(np.clip((vt - v) / 0.6, -4.0, cfg.accel))
        v = max(0.0, v + a * cfg.dt)
        pos += v * cfg.dt
        t += cfg.dt
        T.append(t), S.append(pos), V.append(v), A.append(a)
    T, S, V, A = map(np.asarray, (T, S, V, A))
    A = gaussian_filter1d(A, 10.0)

    # frames
    tf = np.arange(0.0, T[-1], 1.0 / cfg.fps)
    sf = np.interp(tf, T, S)
    vf = np.interp(tf, T, V)
    af = np.interp(tf, T, A)
    x = np.interp(sf, s, xy[:, 0])
    y = np.interp(sf, s, xy[:, 1])
    yaw = np.interp(sf, s, psi)
    kf = np.interp(sf, s, kappa)
    z = world.terrain.height(x, y)
    gx, gy = world.terrain.gradient(x, y)
    along = gx * np.cos(yaw) + gy * np.sin(yaw)
    left = -gx * np.sin(yaw) + gy * np.cos(yaw)
    # body dynamics, low-passed like a suspension (time constant 0.3 s)
    pitch_dyn = _lowpass(-cfg.pitch_per_accel * A, cfg.dt, 0.3)
    roll_dyn = _lowpass(cfg.roll_per_lat_accel * np.interp(S, s, kappa) * V**2, cfg.dt, 0.3)
    pitch = -np.arctan(along) + np.interp(tf, T, pitch_dyn)
    roll = np.arctan(left) + np.interp(tf, T, roll_dyn)
    poses = matrices_from_xyz_ypr(np.column_stack([x, y, z]), np.column_stack([yaw, pitch, roll]))
    idx = np.clip(np.searchsorted(s, sf), 0, len(s) - 1)
    lan = own[idx]
    direct = []
    for k in range(len(tf)):
        lo, hi = np.searchsorted(s, [sf[k] - 5.0, sf[k] + 60.0])
        ids = list(dict.fromkeys(int(i) for i in own[lo:hi]))
        direct.append(tuple(ids) if ids else (int(lan[k]),))
    zpath = world.terrain.height(xy[:, 0], xy[:, 1])
    return Drive(timestamps=cfg.start_time + tf, poses=poses, speed=vf, accel=af,
                 yaw_rate=vf * kf, lanelet=lan, direct=tuple(direct),
                 route=tuple(route), path=np.column_stack([xy, zpath]), path_lanelet=own,
                 distance=sf)


def _lowpass(x: np.ndarray, dt: float, tau: float) -> np.ndarray:
    y = np.empty_like(x)
    acc = x[0]
    k = dt / (tau + dt)
    for i, xi in enumerate(x):
        acc += k * (xi - acc)
        y[i] = acc
    return y
