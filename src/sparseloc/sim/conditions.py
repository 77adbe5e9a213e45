"""Harder worlds for the proving ground: how the light, the weather, the traffic, the paint, the
map and the odometry of a simulated drive can be worse than the clean default.

A :class:`WorldConditions` holds one field per condition (all off by default); ``sparseloc
simulate drive --condition NAME[=VALUE]`` builds one with :func:`parse_conditions` and the
drive's ``sparseloc_sim.json`` records it (``conditions``, and what the faults did:
``condition_faults``). Each condition changes one stage of the simulation and nothing else:

==================  ===========  ===================================================================
condition           stage        what changes
==================  ===========  ===================================================================
night               appearance   dark sky and scene, lit lamps and windows glowing, low beams
rain                appearance   darker, grey sky, lower contrast, streaks, wet road mirroring
low-sun             appearance   the sun 6° high ahead-left of the drive's start: long shadows, glare
traffic=heavy       traffic      6× the cars, a queue of lead cars: borders hidden
worn-paint=SHARE    world        that share of the painted lines: half gone, half worn to traces
moved-light=M       map          one light the drive sees moved M m (horizontal, seeded direction)
missing-light[=N]   map          N lights the drive sees left out of the map
missing-border[=N]  map          N lane borders of the route left out (made ``virtual``)
shifted-border=M    map          one lane border of the route shifted M m sideways
weak-imu            odometry     z, pitch, roll noise ×10 and a 0.1 °/s pitch-rate bias
wheel-slip=SLIP     odometry     a 2 s burst in which the wheels turn SLIP faster than the car moves
==================  ===========  ===================================================================

Map faults change only the written ``map.osm`` (the world, its images and labels keep the
truth; the true map goes to ``groundtruth/map.osm``); odometry conditions only ``odometry.txt``;
appearance, traffic and paint only what the camera sees. Every random choice has its own seeded
stream, so a condition leaves the other stages' random numbers alone, and with no condition
the simulator writes exactly what it wrote before conditions existed.

:data:`ROBUSTNESS_CONDITIONS` names one setting of each condition (and the clean world), for
a command that loops over them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from ..datasets import OdometryModel
from ..datasets.sequence import Odometry
from ..errors import InputError
from ..geometry import PinholeCamera
from ..maps import HdMap, LineString, MapIndex, TrafficLight
from .world import World

PAINT_TYPES = ("line_thin", "line_thick")
SLIP_BURST_S = 2.0                       # s: length of the wheel-slip burst
WEAK_IMU_FACTOR = 10.0                   # z / pitch / roll noise of weak-imu, × the default's
WEAK_IMU_PITCH_BIAS = float(np.radians(0.1))   # rad/s: its pitch-rate bias
LOW_SUN_ELEVATION = float(np.radians(6.0))
LOW_SUN_OFFSET = float(np.radians(25.0))  # rad: the low sun's azimuth left of the start heading
LIGHT_FAULT_RANGE = 80.0                 # m: a moved / missing light is one the drive sees this near

# Streams of the conditions' random choices: [seed, stream].
_WORLD, _MAP, _ODOMETRY = 0x70616E74, 0x6D617066, 0x6F646F6D


@dataclass(frozen=True)
class ConditionSpec:
    """One ``--condition``: its name, the :class:`WorldConditions` field it sets, the value
    kind (``flag``, ``float``, ``int``, ``choice``), the value of a bare ``NAME``, the valid
    range (``low`` < value ≤ ``high`` for floats, ``low`` ≤ value ≤ ``high`` for ints) or
    choices, the stage it changes and its help."""

    name: str
    field: str
    kind: str
    given: object
    low: float = 0.0
    high: float = 0.0
    choices: tuple[str, ...] = ()
    stage: str = ""
    help: str = ""

    def valid(self) -> str:
        """The valid values, in words."""
        if self.kind == "flag":
            return "no value"
        if self.kind == "choice":
            return " or ".join(self.choices)
        if self.kind == "int":
            return f"an integer in {int(self.low)}..{int(self.high)}"
        return f"a number in ({self.low:g}, {self.high:g}]"

    def parse(self, text: str | None):
        """The field value of ``NAME=text`` (``text`` None: a bare ``NAME``); InputError if bad."""
        if text is None:
            return self.given
        bad = InputError(None, f"--condition {self.name}={text}: expected {self.valid()}")
        if self.kind == "flag":
            raise InputError(None, f"--condition {self.name} takes no value, got {self.name}={text}")
        if self.kind == "choice":
            if text.lower() not in self.choices:
                raise bad
            return text.lower()
        try:
            v = int(text) if self.kind == "int" else float(text)
        except ValueError:
            raise bad from None
        ok = (self.low <= v <= self.high) if self.kind == "int" else (np.isfinite(v) and self.low < v <= self.high)
        if not ok:
            raise bad
        return v


CONDITIONS: tuple[ConditionSpec, ...] = (
    ConditionSpec("night", "night", "flag", True, stage="appearance",
                  help="night: dark sky and scene, lit traffic lamps, car lamps and windows glowing, "
                       "the car's low beams lighting the road ahead"),
    ConditionSpec("rain", "rain", "flag", True, stage="appearance",
                  help="rain: darker grey light, lower contrast, rain streaks and drops on the "
                       "windscreen, a wet road mirroring lamps and sky"),
    ConditionSpec("low-sun", "low_sun", "flag", True, stage="appearance",
                  help="a sun 6 deg high, ahead-left of the drive's start: long shadows, glare"),
    ConditionSpec("traffic", "traffic", "choice", "heavy", choices=("normal", "heavy"), stage="traffic",
                  help="traffic=heavy: six times the cars and a queue of cars ahead that hide "
                       "the lane borders"),
    ConditionSpec("worn-paint", "worn_paint", "float", 0.3, 0.0, 1.0, stage="world",
                  help="worn-paint=SHARE (default 0.3): that share of the painted lines is worn "
                       "to traces (half of them) or gone (the other half); the map keeps them"),
    ConditionSpec("moved-light", "moved_light", "float", 4.0, 0.0, 10.0, stage="map",
                  help="moved-light=M (default 4): one traffic light the drive sees is M m off "
                       "in the map (an outdated map)"),
    ConditionSpec("missing-light", "missing_light", "int", 1, 1, 20, stage="map",
                  help="missing-light[=N] (default 1): N lights the drive sees are missing from the map"),
    ConditionSpec("missing-border", "missing_border", "int", 1, 1, 20, stage="map",
                  help="missing-border[=N] (default 1): N lane borders along the route are missing "
                       "from the map (virtual there)"),
    ConditionSpec("shifted-border", "shifted_border", "float", 0.5, 0.0, 3.0, stage="map",
                  help="shifted-border=M (default 0.5): one lane border along the route lies M m "
                       "to one side in the map"),
    ConditionSpec("weak-imu", "weak_imu", "flag", True, stage="odometry",
                  help="odometry of a car without an IMU: z, pitch and roll noise x10 and a "
                       "0.1 deg/s pitch-rate bias (x, y, yaw as before)"),
    ConditionSpec("wheel-slip", "wheel_slip", "float", 0.3, 0.0, 2.0, stage="odometry",
                  help="wheel-slip=SLIP (default 0.3): a 2 s burst mid-drive in which the odometry "
                       "measures SLIP more distance than driven"),
)
SPECS: Mapping[str, ConditionSpec] = {c.name: c for c in CONDITIONS}
CONDITION_NAMES = tuple(SPECS)

# One setting of each condition, by row name, for a robustness table; "clean" is the default world.
ROBUSTNESS_CONDITIONS: Mapping[str, tuple[str, ...]] = {
    "clean": (),
    "night": ("night",),
    "rain": ("rain",),
    "low-sun": ("low-sun",),
    "heavy-traffic": ("traffic=heavy",),
    "worn-paint": ("worn-paint=0.3",),
    "moved-light": ("moved-light=5",),
    "missing-light": ("missing-light",),
    "missing-border": ("missing-border",),
    "shifted-border": ("shifted-border=0.5",),
    "weak-imu": ("weak-imu",),
    "wheel-slip": ("wheel-slip=0.3",),
}

_CLASHES = (("night", "low-sun"), ("rain", "low-sun"))


@dataclass(frozen=True)
class WorldConditions:
    """What makes a simulated world harder; every field off by default (see the module's table)."""

    night: bool = False
    rain: bool = False
    low_sun: bool = False
    traffic: str = "normal"
    worn_paint: float = 0.0       # share of the painted lines
    moved_light: float = 0.0      # m; 0 = none
    missing_light: int = 0
    missing_border: int = 0
    shifted_border: float = 0.0   # m; 0 = none
    weak_imu: bool = False
    wheel_slip: float = 0.0       # relative; 0 = none

    def __post_init__(self) -> None:
        if self.traffic not in SPECS["traffic"].choices:
            raise ValueError(f"traffic must be one of {SPECS['traffic'].choices}, got {self.traffic!r}")
        for spec in CONDITIONS:
            v = getattr(self, spec.field)
            if spec.kind in ("float", "int") and v != 0 and spec.parse(str(v)) != v:
                raise ValueError(f"{spec.name}: expected {spec.valid()}, got {v}")
        on = set(self.to_dict())
        for a, b in _CLASHES:
            if a in on and b in on:
                raise InputError(None, f"--condition {a} and --condition {b} do not go together")

    def to_dict(self) -> dict:
        """The conditions that are on, by name (``{"night": true, "worn-paint": 0.3}``)."""
        out = {}
        for spec in CONDITIONS:
            v = getattr(self, spec.field)
            default = WorldConditions.__dataclass_fields__[spec.field].default
            if v != default:
                out[spec.name] = v
        return out

    @classmethod
    def from_dict(cls, values: Mapping[str, object]) -> WorldConditions:
        """Inverse of :meth:`to_dict` (as read back from ``sparseloc_sim.json``)."""
        unknown = [k for k in values if k not in SPECS]
        if unknown:
            raise ValueError(f"unknown condition(s) {unknown}")
        return cls(**{SPECS[k].field: v for k, v in values.items()})

    @property
    def clean(self) -> bool:
        """No condition is on."""
        return not self.to_dict()

    @property
    def map_faults(self) -> bool:
        return bool(self.moved_light or self.missing_light or self.missing_border or self.shifted_border)


def parse_conditions(specs: Iterable[str]) -> WorldConditions:
    """``["night", "worn-paint=0.3"]`` → :class:`WorldConditions`.

    Raises:
        InputError: an unknown name, a value out of range, a condition given twice, or two
            that clash (night or rain with low-sun); one line naming the option and the choices.
    """
    values: dict[str, object] = {}
    for raw in specs:
        name, eq, text = str(raw).strip().partition("=")
        name = name.strip().lower()
        spec = SPECS.get(name)
        if spec is None:
            raise InputError(None, f"--condition: unknown condition {name!r}; choose from {', '.join(CONDITION_NAMES)}")
        if spec.field in values:
            raise InputError(None, f"--condition {name} is given twice")
        values[spec.field] = spec.parse(text.strip() if eq else None)
    return WorldConditions(**values)


# --------------------------------------------------------------------------- stages


def condition_world(world: World, cond: WorldConditions, seed: int) -> tuple[World, list[dict]]:
    """The world as the camera sees it: ``worn-paint`` wears or removes the paint of that share
    of the painted lane lines (by map line id; the map keeps them). Returns the world and what
    was done."""
    if not cond.worn_paint:
        return world, []
    painted = sorted({ls.id for ls in world.map.lane_borders if ls.type in PAINT_TYPES}
                     & {m.line_id for m in world.markings})
    rng = np.random.default_rng([seed, _WORLD])
    n = max(1, int(round(cond.worn_paint * len(painted)))) if painted else 0
    chosen = [painted[i] for i in np.sort(rng.permutation(len(painted))[:n])]
    gone = set(chosen[::2])
    worn = set(chosen[1::2])
    marks = [m if m.line_id not in worn else dataclasses.replace(m, wear=1.0)
             for m in world.markings if m.line_id not in gone]
    return (dataclasses.replace(world, markings=marks),
            [{"kind": "worn-paint", "lines_gone": sorted(gone), "lines_worn": sorted(worn),
              "painted_lines": len(painted)}])


def traffic_options(cond: WorldConditions) -> dict:
    """Keyword arguments of :class:`~sparseloc.sim.traffic.Traffic` for the conditions."""
    return {"heavy": True} if cond.traffic == "heavy" else {}


def low_sun_azimuth(drive) -> float:
    """Azimuth (rad) of the low sun: ahead-left of the drive's first heading."""
    R = np.asarray(drive.poses[0])[:3, :3]
    return float(np.arctan2(R[1, 0], R[0, 0]) + LOW_SUN_OFFSET)


def renderer_sun(cond: WorldConditions, drive) -> np.ndarray | None:
    """(3,) sun the ground shadows are baked for (the low sun), or None for the default."""
    if not cond.low_sun:
        return None
    from .ground import sun_vector

    return sun_vector(LOW_SUN_ELEVATION, low_sun_azimuth(drive))


def condition_look(look, cond: WorldConditions, drive):
    """The frame's look (a :class:`~sparseloc.sim.render.Appearance`) under the appearance
    conditions: the random look's camera (blur, JPEG quality, sensor noise) is kept, its light
    and sky are replaced."""
    if cond.night:
        look = dataclasses.replace(
            look, name="night", sun_elevation=-0.3, shadow_strength=0.0, exposure=1.0,
            color_temperature=4300.0, sky_zenith=(3.0, 5.0, 12.0), sky_horizon=(30.0, 26.0, 34.0),
            haze=0.004, light_level=0.05, headlights=1.0, bloom=1.0,
            noise_sigma=max(look.noise_sigma, 4.0))
    if cond.rain:
        if cond.night:
            look = dataclasses.replace(look, name="night-rain", haze=0.012)
        else:
            look = dataclasses.replace(
                look, name="rain", sun_elevation=float(np.radians(45.0)), shadow_strength=0.03,
                exposure=0.72 * look.exposure, color_temperature=7400.0, sky_zenith=(112.0, 117.0, 124.0),
                sky_horizon=(150.0, 153.0, 158.0), haze=0.018, bloom=0.3)
        look = dataclasses.replace(look, wet=0.85, rain=0.8)
    if cond.low_sun:
        look = dataclasses.replace(
            look, name="low-sun", sun_elevation=LOW_SUN_ELEVATION, sun_azimuth=low_sun_azimuth(drive),
            shadow_strength=0.92, exposure=1.0, color_temperature=3600.0, sky_zenith=(78.0, 118.0, 190.0),
            sky_horizon=(246.0, 212.0, 168.0), haze=0.004, glare=1.0, bloom=0.5)
    return look


def route_lights(hd: HdMap, drive, camera: PinholeCamera, max_range: float = LIGHT_FAULT_RANGE,
                 step: int = 3) -> list[int]:
    """Sorted ids of the map's lights in the camera's view within ``max_range`` m of the
    drive's true poses (every ``step``-th frame)."""
    index = MapIndex(hd)
    seen: set[int] = set()
    for T in np.asarray(drive.poses)[::max(1, step)]:
        seen.update(int(t.id) for t in index.visible(T, camera, max_range=max_range).lights)
    return sorted(seen)


def route_borders(hd: HdMap, drive, min_length: float = 10.0) -> list[int]:
    """Sorted ids of the visible bounds (at least ``min_length`` m) of the lanelets the drive uses."""
    used = {int(i) for i in np.unique(drive.path_lanelet)}
    ids = {b for i in used if i in hd.lanelets for b in (hd.lanelets[i].left, hd.lanelets[i].right)}
    return sorted(i for i in ids if hd.lines[i].visible and hd.lines[i].length >= min_length)


def line_normals(points: np.ndarray) -> np.ndarray:
    """(M,3) horizontal unit normals (left of the direction of travel) of a polyline (M,3)."""
    P = np.asarray(points, dtype=float)
    d = np.gradient(P[:, :2], axis=0) if len(P) > 1 else np.array([[1.0, 0.0]])
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return np.column_stack([-d[:, 1], d[:, 0], np.zeros(len(d))])


def _pick(rng: np.random.Generator, ids: list[int], n: int, what: str, cond_name: str) -> list[int]:
    if len(ids) < n:
        raise InputError(None, f"--condition {cond_name}: the drive has {len(ids)} {what} to choose "
                               f"from, needs {n}; drive longer or choose another seed")
    return sorted(int(ids[i]) for i in rng.choice(len(ids), size=n, replace=False))


def condition_map(hd: HdMap, cond: WorldConditions, drive, camera: PinholeCamera,
                  seed: int) -> tuple[HdMap, list[dict]]:
    """The map as written to ``map.osm``: an outdated one under the map faults (the lights and
    borders chosen among those the drive sees, seeded). Returns the map and what was done."""
    if not cond.map_faults:
        return hd, []
    rng = np.random.default_rng([seed, _MAP])
    lights, lines = dict(hd.traffic_lights), dict(hd.lines)
    rules, lanelets = dict(hd.rules), dict(hd.lanelets)
    done: list[dict] = []
    light_ids = route_lights(hd, drive, camera) if (cond.moved_light or cond.missing_light) else []
    if cond.moved_light:
        (lid,) = _pick(rng, light_ids, 1, "traffic lights in view", "moved-light")
        light_ids.remove(lid)
        a = rng.uniform(0.0, 2.0 * np.pi)
        offset = cond.moved_light * np.array([np.cos(a), np.sin(a), 0.0])
        t = lights[lid]
        lights[lid] = TrafficLight(t.id, t.points + offset, t.height, t.facing, t.subtype, t.attributes)
        done.append({"kind": "moved-light", "light": lid, "distance_m": float(cond.moved_light),
                     "from": [float(v) for v in t.center], "to": [float(v) for v in lights[lid].center]})
    if cond.missing_light:
        gone = _pick(rng, light_ids, cond.missing_light, "traffic lights in view", "missing-light")
        for lid in gone:
            del lights[lid]
        for rid, rule in list(rules.items()):
            keep = tuple(i for i in rule.lights if i not in gone)
            if keep:
                rules[rid] = dataclasses.replace(rule, lights=keep)
            else:
                del rules[rid]
        for k, ll in lanelets.items():
            if any(r not in rules for r in ll.regulatory):
                lanelets[k] = dataclasses.replace(ll, regulatory=tuple(r for r in ll.regulatory if r in rules))
        done.append({"kind": "missing-light", "lights": gone})
    border_ids = route_borders(hd, drive) if (cond.missing_border or cond.shifted_border) else []
    if cond.shifted_border:
        (bid,) = _pick(rng, border_ids, 1, "lane borders", "shifted-border")
        border_ids.remove(bid)
        side = float(rng.choice([-1.0, 1.0]))
        ls = lines[bid]
        lines[bid] = LineString(ls.id, ls.points + side * cond.shifted_border * line_normals(ls.points),
                                ls.type, ls.subtype, ls.attributes)
        done.append({"kind": "shifted-border", "line": bid, "shift_m": side * float(cond.shifted_border),
                     "border_type": ls.type})
    if cond.missing_border:
        gone = _pick(rng, border_ids, cond.missing_border, "lane borders", "missing-border")
        for bid in gone:
            ls = lines[bid]
            lines[bid] = LineString(ls.id, ls.points, "virtual", "", ls.attributes)
        done.append({"kind": "missing-border", "lines": gone, "border_types": [hd.lines[b].type for b in gone]})
    return HdMap(hd.origin, lines, lanelets, lights, rules), done


def condition_odometry_model(model: OdometryModel, cond: WorldConditions) -> OdometryModel:
    """The odometry's noise model: ``weak-imu`` has ×10 z / pitch / roll noise and a pitch-rate bias."""
    if not cond.weak_imu:
        return model
    return dataclasses.replace(model, sigma_z=model.sigma_z * WEAK_IMU_FACTOR,
                               sigma_pitch=model.sigma_pitch * WEAK_IMU_FACTOR,
                               sigma_roll=model.sigma_roll * WEAK_IMU_FACTOR,
                               pitch_rate_bias=WEAK_IMU_PITCH_BIAS)


def condition_odometry(odo: Odometry, drive, cond: WorldConditions, seed: int) -> tuple[Odometry, list[dict]]:
    """The measured odometry after the odometry faults: ``wheel-slip`` scales the measured
    translation of every step in a 2 s burst (starting at a seeded moment, while the car moves
    faster than 4 m/s, in the middle 60 % of the drive) by 1 + SLIP."""
    if not cond.wheel_slip:
        return odo, []
    rng = np.random.default_rng([seed, _ODOMETRY])
    n = len(odo.deltas)
    moving = np.flatnonzero(np.asarray(drive.speed)[:n] > 4.0)
    mid = moving[(moving >= 0.2 * n) & (moving <= 0.8 * n)]
    if not len(mid):
        raise InputError(None, "--condition wheel-slip: the drive never moves faster than 4 m/s "
                               "in its middle part; drive longer or choose another seed")
    t0 = float(odo.t_from[int(rng.choice(mid))])
    burst = (odo.t_from >= t0) & (odo.t_from < t0 + SLIP_BURST_S)
    deltas = odo.deltas.copy()
    deltas[burst, :3, 3] *= 1.0 + cond.wheel_slip
    return (dataclasses.replace(odo, deltas=deltas),
            [{"kind": "wheel-slip", "slip": float(cond.wheel_slip), "t_start": t0,
              "t_end": float(odo.t_to[burst][-1]), "steps": int(burst.sum())}])
