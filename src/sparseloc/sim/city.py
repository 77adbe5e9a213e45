"""Seeded city generator: a street grid with curves, T- and X-intersections, 1–3 lanes per
direction, markings, curbs, sidewalks, parking lanes with parked cars, traffic lights on poles
and mast arms, buildings, trees and gentle hills. The result is a :class:`World` whose HdMap is
exactly what is painted (line types match the paint), plus the drivable area's edges inside
intersections as unpainted ``road_border`` lines (:mod:`sparseloc.sim.edges`: the label ends
there), ready to be written as Lanelet2.

Right-hand traffic. Geometry is built in 2D and lifted onto the terrain.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..maps import GeoOrigin, HdMap, Lanelet, LineString, TrafficLight, TrafficLightRule
from .edges import drivable_edges
from .world import Box3d, Curb, GroundPolygon, Marking, Terrain, Tree, World

DEFAULT_ORIGIN = GeoOrigin(lat=48.99, lon=8.40, alt=115.0)
GROUND_LAYERS = ("grass", "sidewalk", "road", "parking", "crosswalk", "parking_bay")


@dataclass(frozen=True)
class CityConfig:
    """Knobs of the generator (lengths in metres)."""

    blocks_x: int = 5                       # intersections per row
    blocks_y: int = 5
    block_size: tuple[float, float] = (85.0, 130.0)
    jitter: float = 8.0                     # intersection position noise
    drop_edge_prob: float = 0.15            # removed streets → T-intersections
    curve_prob: float = 0.35                # streets with a bend
    curve_bend: tuple[float, float] = (6.0, 16.0)
    lane_width: tuple[float, float] = (3.1, 3.6)
    lanes_weights: tuple[float, float, float] = (0.5, 0.35, 0.15)  # P(1, 2, 3 lanes per direction)
    parking_prob: float = 0.4
    parking_width: float = 2.3
    sidewalk_width: tuple[float, float] = (2.5, 4.0)
    light_prob_x: float = 0.85              # traffic lights at 4-way intersections
    light_prob_t: float = 0.4
    mast_arm_prob: float = 0.45
    hill_amplitude: tuple[float, float] = (1.0, 4.0)
    hill_wavelength: tuple[float, float] = (350.0, 900.0)
    wear: tuple[float, float] = (0.0, 0.5)  # base wear range per city
    worn_line_prob: float = 0.15
    building_prob: float = 0.85
    tree_spacing: tuple[float, float] = (9.0, 22.0)
    parked_occupancy: tuple[float, float] = (0.35, 0.85)
    road_edges: bool = True                 # the drivable area's edges in intersections as road_border lines
    origin: GeoOrigin = DEFAULT_ORIGIN


@dataclass
class _Street:
    a: int
    b: int
    center: np.ndarray          # (M,2) centre line from a to b
    nf: int                     # lanes a→b (right side)
    nb: int                     # lanes b→a
    w: float                    # lane width
    park_f: bool                # parking lane right of the a→b lanes
    park_b: bool
    sidewalk: float
    park_w: float = 2.3
    normal: np.ndarray = field(default=None)  # (M,2) left normal
    fwd_lanes: list = field(default_factory=list)   # lanelet ids a→b, index 0 next to the centre
    bwd_lanes: list = field(default_factory=list)   # lanelet ids b→a

    def offset(self, o: float) -> np.ndarray:
        return self.center + o * self.normal

    @property
    def half_road(self) -> tuple[float, float]:
        """Distance from the centre line to the outer curb on the a→b right side and left side."""
        r = self.nf * self.w + (self.park_w if self.park_f else 0.0)
        l = self.nb * self.w + (self.park_w if self.park_b else 0.0)
        return r, l


class _Ids:
    def __init__(self, start: int = 1000):
        self.n = start

    def __call__(self) -> int:
        self.n += 1
        return self.n


def _normals(P: np.ndarray) -> np.ndarray:
    """(M,2) unit left normals of a polyline (central differences)."""
    d = np.gradient(P, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.stack([-d[:, 1], d[:, 0]], axis=1)


def _hermite(p0, t0, p1, t1, n: int = 14) -> np.ndarray:
    """(n,2) cubic Hermite curve from p0 (tangent t0) to p1 (tangent t1), tangents unit."""
    L = np.linalg.norm(np.asarray(p1) - p0)
    s = np.linspace(0, 1, n)[:, None]
    h00 = 2 * s**3 - 3 * s**2 + 1
    h10 = s**3 - 2 * s**2 + s
    h01 = -2 * s**3 + 3 * s**2
    h11 = s**3 - s**2
    return h00 * p0 + h10 * L * np.asarray(t0) + h01 * p1 + h11 * L * np.asarray(t1)


def _resample(P: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    n = max(2, int(np.ceil(s[-1] / step)) + 1)
    t = np.linspace(0, s[-1], n)
    return np.stack([np.interp(t, s, P[:, k]) for k in range(P.shape[1])], axis=1)


def _strip(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Polygon (M,2) of the band between two polylines running the same way."""
    return np.concatenate([left, right[::-1]])


def _grid(cfg: CityConfig, rng: np.random.Generator):
    """Intersections (N,2) and street edges [(i, j)] of a jittered grid with some streets dropped."""
    nx, ny = cfg.blocks_x, cfg.blocks_y
    xs = np.concatenate([[0], np.cumsum(rng.uniform(*cfg.block_size, nx - 1))])
    ys = np.concatenate([[0], np.cumsum(rng.uniform(*cfg.block_size, ny - 1))])
    nodes = np.array([[x, y] for y in ys for x in xs]) + rng.uniform(-cfg.jitter, cfg.jitter, (nx * ny, 2))
    idx = lambda i, j: j * nx + i  # noqa: E731
    edges = [(idx(i, j), idx(i + 1, j)) for j in range(ny) for i in range(nx - 1)]
    edges += [(idx(i, j), idx(i, j + 1)) for j in range(ny - 1) for i in range(nx)]
    order = rng.permutation(len(edges))
    keep = set(range(len(edges)))
    deg = np.zeros(nx * ny, dtype=int)
    for a, b in edges:
        deg[a] += 1
        deg[b] += 1
    for k in order:
        if rng.random() >= cfg.drop_edge_prob:
            continue
        a, b = edges[k]
        if deg[a] <= 2 or deg[b] <= 2:   # never a dead end or an isolated corner
            continue
        trial = keep - {k}
        if _connected(len(nodes), [edges[e] for e in trial]):
            keep = trial
            deg[a] -= 1
            deg[b] -= 1
    return nodes, [edges[k] for k in sorted(keep)]


def _connected(n: int, edges) -> bool:
    adj = [[] for _ in range(n)]
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    seen, stack = {0}, [0]
    while stack:
        for m in adj[stack.pop()]:
            if m not in seen:
                seen.add(m)
                stack.append(m)
    return len(seen) == n


class _Builder:
    """Accumulates map primitives and scenery while the city is laid out."""

    def __init__(self, cfg: CityConfig, rng: np.random.Generator, terrain: Terrain):
        self.cfg, self.rng, self.terrain = cfg, rng, terrain
        self.id = _Ids()
        self.lines: dict[int, LineString] = {}
        self.lanelets: dict[int, Lanelet] = {}
        self.lights: dict[int, TrafficLight] = {}
        self.rules: dict[int, TrafficLightRule] = {}
        self.ground: list[GroundPolygon] = []
        self.markings: list[Marking] = []
        self.curbs: list[Curb] = []
        self.boxes: list[Box3d] = []
        self.trees: list[Tree] = []
        self.base_wear = rng.uniform(*cfg.wear)
        self.yellow_centre = rng.random() < 0.3
        self.dash = (3.0, 6.0) if rng.random() < 0.6 else (3.0, 9.0)

    def lift(self, P2: np.ndarray, dz: float = 0.0) -> np.ndarray:
        return np.column_stack([P2, self.terrain.height(P2[:, 0], P2[:, 1]) + dz])

    def wear(self) -> float:
        if self.rng.random() < self.cfg.worn_line_prob:
            return float(self.rng.uniform(0.6, 0.9))
        return float(np.clip(self.base_wear + self.rng.normal(0, 0.15), 0.0, 0.9))

    def line(self, P2: np.ndarray, typ: str, subtype: str = "", paint: bool = True,
             color: str = "white") -> int:
        """Add a map line string and its paint or curb; returns its id."""
        i = self.id()
        self.lines[i] = LineString(i, self.lift(P2), typ, subtype)
        if paint and typ in ("line_thin", "line_thick"):
            self.markings.append(Marking(P2.copy(), 0.12 if typ == "line_thin" else 0.25,
                                         subtype or "solid", color, self.wear(), self.dash, i))
        elif paint and typ == "stop_line":
            self.markings.append(Marking(P2.copy(), 0.3, "stop", "white", self.wear(), self.dash, i))
        elif paint and typ == "curbstone":
            self.curbs.append(Curb(P2.copy(), 0.12 if subtype != "low" else 0.05, i))
        return i

    def lanelet(self, left: int, right: int, li: bool = False, ri: bool = False) -> int:
        i = self.id()
        self.lanelets[i] = Lanelet(i, left, right, "road", li, ri,
                                   attributes={"one_way": "yes", "location": "urban",
                                               "speed_limit": "50"})
        return i


def _build_street(bld: _Builder, st: _Street) -> dict:
    """Lines, lanelets, ground, parking and sidewalk of one street; returns its line ids."""
    rng = bld.rng
    w = st.w
    centre_color = "yellow" if bld.yellow_centre else "white"
    n_total = st.nf + st.nb
    if n_total == 2:
        centre_type = ("line_thin", "dashed") if rng.random() < 0.7 else ("line_thin", "solid")
    else:
        centre_type = ("line_thin", "solid_solid")
    ids = {"centre": bld.line(st.offset(0.0), *centre_type, color=centre_color)}
    fwd = [ids["centre"]]
    for k in range(1, st.nf + 1):
        last = k == st.nf
        if not last:
            fwd.append(bld.line(st.offset(-k * w), "line_thin", "dashed"))
        elif st.park_f:
            fwd.append(bld.line(st.offset(-k * w), "line_thin", "solid"))
        else:
            fwd.append(bld.line(st.offset(-k * w), "curbstone", "high"))
    bwd = [ids["centre"]]
    for k in range(1, st.nb + 1):
        last = k == st.nb
        if not last:
            bwd.append(bld.line(st.offset(k * w), "line_thin", "dashed"))
        elif st.park_b:
            bwd.append(bld.line(st.offset(k * w), "line_thin", "solid"))
        else:
            bwd.append(bld.line(st.offset(k * w), "curbstone", "high"))
    st.fwd_lanes = [bld.lanelet(fwd[k], fwd[k + 1]) for k in range(st.nf)]
    st.bwd_lanes = [bld.lanelet(bwd[k], bwd[k + 1], True, True) for k in range(st.nb)]

    right, left = st.half_road
    # parking lanes: ground, bay paint, outer curb (a map line bounding no lanelet), parked cars
    for side, park, n in ((-1, st.park_f, st.nf), (1, st.park_b, st.nb)):
        edge = n * w
        if park:
            outer = edge + st.park_w
            bld.line(st.offset(side * outer), "curbstone", "high")
            bld.ground.append(GroundPolygon("parking", _strip(st.offset(side * edge), st.offset(side * outer))))
            _parking_bays_and_cars(bld, st, side, edge, outer)
    # road surface, sidewalks
    bld.ground.append(GroundPolygon("road", _strip(st.offset(left), st.offset(-right))))
    for side, off in ((-1, right), (1, left)):
        inner, outer = st.offset(side * off), st.offset(side * (off + st.sidewalk))
        bld.ground.append(GroundPolygon("sidewalk", _strip(inner, outer)))
    return {"fwd": fwd, "bwd": bwd}


def _parking_bays_and_cars(bld: _Builder, st: _Street, side: int, edge: float, outer: float) -> None:
    rng = bld.rng
    P = st.center
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    occupancy = rng.uniform(*bld.cfg.parked_occupancy)
    slot = 6.0
    for s0 in np.arange(8.0, s[-1] - 8.0 - slot, slot):
        c0 = np.array([np.interp(s0, s, P[:, 0]), np.interp(s0, s, P[:, 1])])
        k = min(np.searchsorted(s, s0), len(P) - 1)
        n = st.normal[k]
        t = np.array([n[1], -n[0]])
        a = c0 + side * edge * n
        b = c0 + side * outer * n
        bld.ground.append(GroundPolygon("parking_bay", np.stack([a, b, b + 0.12 * t, a + 0.12 * t])))
        if rng.random() < occupancy:
            mid = c0 + side * 0.5 * (edge + outer) * n + t * (slot / 2 + rng.uniform(-0.4, 0.4))
            z = float(bld.terrain.height(mid[0], mid[1]))
            yaw = float(np.arctan2(t[1], t[0]) + (0 if side < 0 else np.pi))
            L, W, H = rng.uniform(3.9, 4.9), rng.uniform(1.7, 1.95), rng.uniform(1.4, 1.9)
            bld.boxes.append(Box3d(np.array([mid[0], mid[1], z + H / 2]), np.array([L, W, H]), yaw,
                                   _car_color(rng), "car"))


def _car_color(rng) -> tuple[int, int, int]:
    palette = [(200, 200, 205), (30, 30, 35), (120, 125, 130), (160, 20, 25), (20, 50, 120),
               (235, 235, 230), (90, 60, 40), (40, 90, 60)]
    c = np.array(palette[rng.integers(len(palette))]) + rng.integers(-12, 12, 3)
    return tuple(int(v) for v in np.clip(c, 0, 255))


def _street_scenery(bld: _Builder, st: _Street, trim: float) -> None:
    """Trees on the sidewalks and buildings behind them, away from the street ends."""
    rng, cfg = bld.rng, bld.cfg
    P = st.center
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    right, left = st.half_road
    for side, off in ((-1, right), (1, left)):
        # trees
        if rng.random() < 0.7:
            pos = trim
            while pos < s[-1] - trim:
                k = min(np.searchsorted(s, pos), len(P) - 1)
                c = P[k] + side * (off + st.sidewalk * 0.7) * st.normal[k]
                z = float(bld.terrain.height(c[0], c[1]))
                bld.trees.append(Tree(np.array([c[0], c[1], z]), rng.uniform(2.0, 3.5),
                                      rng.uniform(0.12, 0.25), rng.uniform(1.5, 3.2),
                                      (int(rng.integers(40, 80)), int(rng.integers(90, 140)),
                                       int(rng.integers(35, 70)))))
                pos += rng.uniform(*cfg.tree_spacing)
        # buildings
        pos = trim + 2.0
        while pos < s[-1] - trim - 8.0:
            front = min(rng.uniform(10, 32), s[-1] - trim - pos)
            if front < 8:
                break
            if rng.random() < cfg.building_prob:
                k = min(np.searchsorted(s, pos + front / 2), len(P) - 1)
                n = st.normal[k]
                t = np.array([n[1], -n[0]])  # along a→b
                depth = rng.uniform(10, 20)
                setback = rng.uniform(0.5, 4.0)
                c = P[k] + side * (off + st.sidewalk + setback + depth / 2) * n
                h = rng.uniform(6, 26)
                z = float(bld.terrain.height(c[0], c[1])) - 0.5
                grey = int(rng.integers(110, 220))
                tint = rng.integers(-25, 25, 3)
                color = tuple(int(v) for v in np.clip(np.array([grey, grey - 5, grey - 15]) + tint, 0, 255))
                bld.boxes.append(Box3d(np.array([c[0], c[1], z + h / 2]), np.array([front - 1.0, depth, h]),
                                       float(np.arctan2(t[1], t[0])), color, "building"))
            pos += front + rng.uniform(0, 4)


def _light_pole(bld: _Builder, foot: np.ndarray, facing: np.ndarray, over: np.ndarray | None,
                light_height: float) -> int:
    """Pole at ``foot`` (2,), light facing ``facing``; with a mast arm reaching to ``over``."""
    rng = bld.rng
    z0 = float(bld.terrain.height(foot[0], foot[1]))
    pole_h = light_height + 0.8 if over is None else light_height + 1.0
    bld.boxes.append(Box3d(np.array([foot[0], foot[1], z0 + pole_h / 2]), np.array([0.18, 0.18, pole_h]),
                           0.0, (70, 72, 75), "pole"))
    pos = foot + 0.25 * facing
    if over is not None:
        d = over - foot
        L = float(np.linalg.norm(d))
        mid = foot + d / 2
        bld.boxes.append(Box3d(np.array([mid[0], mid[1], z0 + pole_h - 0.3]), np.array([L, 0.15, 0.15]),
                               float(np.arctan2(d[1], d[0])), (70, 72, 75), "arm"))
        pos = over + 0.2 * facing
    zc = z0 + light_height + 0.5
    i = bld.id()
    bld.lights[i] = TrafficLight.from_box(i, [pos[0], pos[1], zc], 0.35, rng.choice([0.9, 1.0, 1.1]),
                                          facing)
    return i


def _build_intersection(bld: _Builder, node: int, center: np.ndarray, ends: list, lit: bool) -> None:
    """Connector lanelets, surface, stop lines and lights of one intersection.

    ``ends``: per incident street: (street, at_b: bool, line ids dict).
    """
    rng = bld.rng
    approaches = []
    for st, at_b, ids in ends:
        k = -1 if at_b else 0
        P = st.center[k]
        n = st.normal[k]
        t = (st.center[-1] - st.center[-2]) if at_b else (st.center[0] - st.center[1])
        t = t / np.linalg.norm(t)          # direction pointing INTO the intersection
        # lanes arriving at this end and leaving from it
        incoming = st.fwd_lanes if at_b else st.bwd_lanes
        outgoing = st.bwd_lanes if at_b else st.fwd_lanes
        # right-hand normal of the arriving direction
        nr = -n if at_b else n
        approaches.append(dict(st=st, at_b=at_b, P=P, t=t, nr=nr, incoming=incoming,
                               outgoing=outgoing, ids=ids))
    # surface: convex hull of the street-end cross sections, each also pushed across the
    # intersection so that corners (and the far side of a T) are square, not cut diagonally
    from scipy.spatial import ConvexHull

    reach = max(max(a["st"].half_road) for a in approaches)
    pts = []
    for a in approaches:
        right, left = a["st"].half_road
        ro, lo = (right, left) if a["at_b"] else (left, right)
        ahead = float(np.linalg.norm(center - a["P"])) + reach
        for e in (a["P"] + a["nr"] * ro, a["P"] - a["nr"] * lo):
            pts += [e, e + a["t"] * ahead]
    pts = np.array(pts)
    hull = pts[ConvexHull(pts).vertices]
    bld.ground.append(GroundPolygon("road", hull))
    grow = (hull - center) / np.linalg.norm(hull - center, axis=1, keepdims=True) * 3.0
    bld.ground.append(GroundPolygon("sidewalk", hull + grow))

    def bound_end(lid, inverted, start):
        P = bld.lines[lid].points
        if inverted:
            P = P[::-1]
        return P[0 if start else -1, :2]

    # connectors: incoming lane → outgoing lanes of the other approaches. Every incoming lane
    # gets at least one way on: straight when there is a street ahead, else the turns share them.
    def turn_of(a, b) -> str:
        out_dir = -b["t"]
        if float(a["t"] @ out_dir) > 0.7:
            return "straight"
        return "left" if a["t"][0] * out_dir[1] - a["t"][1] * out_dir[0] > 0 else "right"

    for a in approaches:
        if not a["incoming"]:
            continue
        targets = [(b, turn_of(a, b)) for b in approaches if b is not a and b["outgoing"]]
        kinds = {k for _, k in targets}
        n = len(a["incoming"])
        for b, kind in targets:
            out_dir = -b["t"]
            m = len(b["outgoing"])
            if kind == "straight":
                lanes = range(n)
            elif "straight" in kinds:
                lanes = [0] if kind == "left" else [n - 1]
            elif len(kinds) == 2:          # T from the stem: left half turns left, the rest right
                half = (n + 1) // 2
                lanes = range(half) if kind == "left" else range(n - half if n > 1 else 0, n)
            else:                          # a corner: every lane turns
                lanes = range(n)
            pairs = [(i, min(i, m - 1)) if kind != "right" or "straight" not in kinds
                     else (i, m - 1) for i in lanes]
            for i, j in pairs:
                lin = bld.lanelets[a["incoming"][i]]
                lout = bld.lanelets[b["outgoing"][j]]
                bounds = []
                for side in ("left", "right"):
                    p0 = bound_end(getattr(lin, side), getattr(lin, side + "_inverted"), start=False)
                    p1 = bound_end(getattr(lout, side), getattr(lout, side + "_inverted"), start=True)
                    P = _hermite(p0, a["t"], p1, out_dir)
                    bounds.append(bld.line(P, "virtual", paint=False))
                bld.lanelet(bounds[0], bounds[1])
    if not lit:
        return
    # stop lines, lights and their rules, one rule per approach
    for a in approaches:
        if not a["incoming"]:
            continue
        st = a["st"]
        inner = bound_end(bld.lanelets[a["incoming"][0]].left, bld.lanelets[a["incoming"][0]].left_inverted, False)
        last = bld.lanelets[a["incoming"][-1]]
        outer = bound_end(last.right, last.right_inverted, False)
        back = -a["t"] * 1.5
        stop = bld.line(np.stack([inner + back, outer + back]), "stop_line")
        # zebra crossing just inside the intersection edge, across the whole street
        right, left = st.half_road
        ro, lo = (right, left) if a["at_b"] else (left, right)
        if rng.random() < 0.6:
            z0 = a["P"] - a["t"] * 0.3
            bld.ground.append(GroundPolygon("crosswalk", np.stack([
                z0 + a["nr"] * ro, z0 - a["nr"] * lo, z0 - a["nr"] * lo + a["t"] * 3.5,
                z0 + a["nr"] * ro + a["t"] * 3.5])))
        foot = a["P"] + a["nr"] * (ro + 1.2) + a["t"] * 1.0
        facing = -a["t"]
        lights = []
        lh = float(rng.uniform(2.3, 3.3))
        lights.append(_light_pole(bld, foot, facing, None, lh))
        if rng.random() < bld.cfg.mast_arm_prob or len(a["incoming"]) >= 2:
            over = a["P"] + a["nr"] * (ro * 0.35) + a["t"] * 1.0
            foot2 = a["P"] + a["nr"] * (ro + 1.6) + a["t"] * 2.5
            lights.append(_light_pole(bld, foot2, facing, over + a["t"] * 1.5, float(rng.uniform(4.6, 5.3))))
        rid = bld.id()
        bld.rules[rid] = TrafficLightRule(rid, tuple(lights), stop)
        for lid in a["incoming"]:
            ll = bld.lanelets[lid]
            bld.lanelets[lid] = Lanelet(ll.id, ll.left, ll.right, ll.subtype, ll.left_inverted,
                                        ll.right_inverted, (rid,), ll.attributes)


def generate_city(seed: int = 0, config: CityConfig | None = None, name: str | None = None) -> World:
    """Build a seeded city: the HD map of what is painted, plus scenery.

    Same seed and config → identical world.
    """
    cfg = config or CityConfig()
    rng = np.random.default_rng(seed)
    amp = rng.uniform(*cfg.hill_amplitude)
    waves = []
    for _ in range(3):
        lam = rng.uniform(*cfg.hill_wavelength)
        ang = rng.uniform(0, np.pi)
        k = 2 * np.pi / lam
        waves.append([amp * rng.uniform(0.3, 1.0), k * np.cos(ang), k * np.sin(ang), rng.uniform(0, 2 * np.pi)])
    terrain = Terrain(0.0, np.array(waves))
    bld = _Builder(cfg, rng, terrain)

    nodes, edges = _grid(cfg, rng)
    # street cross sections
    streets: list[_Street] = []
    for a, b in edges:
        lanes = int(rng.choice([1, 2, 3], p=np.array(cfg.lanes_weights) / sum(cfg.lanes_weights)))
        st = _Street(a, b, None, lanes, lanes, float(rng.uniform(*cfg.lane_width)),
                     bool(rng.random() < cfg.parking_prob), bool(rng.random() < cfg.parking_prob),
                     float(rng.uniform(*cfg.sidewalk_width)), cfg.parking_width)
        streets.append(st)
    # intersection radius: clear of every incident street's full width
    radius = np.zeros(len(nodes))
    for st in streets:
        half = max(st.half_road) + st.sidewalk
        radius[st.a] = max(radius[st.a], half + 2.0)
        radius[st.b] = max(radius[st.b], half + 2.0)
    for st in streets:
        pa, pb = nodes[st.a], nodes[st.b]
        d = (pb - pa) / np.linalg.norm(pb - pa)
        p0, p1 = pa + d * radius[st.a], pb - d * radius[st.b]
        L = np.linalg.norm(p1 - p0)
        if rng.random() < cfg.curve_prob and L > 60:
            bend = rng.uniform(*cfg.curve_bend) * rng.choice([-1, 1])
            nrm = np.array([-d[1], d[0]])
            # straight stubs at both ends, a smooth bend between (keeps intersections square)
            stub = min(15.0, L * 0.2)
            q0, q1 = p0 + d * stub, p1 - d * stub
            mid = (q0 + q1) / 2 + nrm * bend
            s = np.linspace(0, 1, 40)[:, None]
            bez = (1 - s) ** 2 * q0 + 2 * (1 - s) * s * (2 * mid - (q0 + q1) / 2) + s**2 * q1
            C = np.concatenate([p0[None], _hermite(p0, d, q0, d, 4)[1:-1], bez,
                                _hermite(q1, d, p1, d, 4)[1:-1], p1[None]])
            C = _resample(C, 2.0)
        else:
            C = _resample(np.stack([p0, p1]), 2.0)
        st.center = C
        st.normal = _normals(C)
    line_ids = [_build_street(bld, st) for st in streets]
    for st in streets:
        _street_scenery(bld, st, trim=4.0)
    # intersections
    for node in range(len(nodes)):
        ends = [(st, st.b == node, ids) for st, ids in zip(streets, line_ids) if node in (st.a, st.b)]
        deg = len(ends)
        if deg < 2:
            continue
        p = cfg.light_prob_x if deg >= 4 else (cfg.light_prob_t if deg == 3 else 0.0)
        _build_intersection(bld, node, nodes[node], ends, bool(rng.random() < p))

    hd = HdMap(cfg.origin, bld.lines, bld.lanelets, bld.lights, bld.rules)
    if cfg.road_edges:   # after every other element: their ids and the scenery stay as without
        for P in drivable_edges(hd):
            bld.line(P, "road_border", paint=False)
        hd = HdMap(cfg.origin, bld.lines, bld.lanelets, bld.lights, bld.rules)
    lo = nodes.min(axis=0) - 60
    hi = nodes.max(axis=0) + 60
    bld.ground.append(GroundPolygon("grass", np.array([[lo[0], lo[1]], [hi[0], lo[1]],
                                                        [hi[0], hi[1]], [lo[0], hi[1]]])))
    bld.ground.sort(key=lambda g: GROUND_LAYERS.index(g.kind))  # stable: drawn bottom to top
    return World(map=hd, terrain=terrain, ground=bld.ground, markings=bld.markings,
                 curbs=bld.curbs, boxes=bld.boxes, trees=bld.trees,
                 bounds=(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])), seed=seed,
                 name=name or f"city-{seed}")
