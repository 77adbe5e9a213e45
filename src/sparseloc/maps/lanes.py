"""Building an :class:`HdMap` from lane-based formats (Lyft Level 5, Argoverse 2).

Those formats store each lane with its own copy of its left and right boundary, in the lane's
direction, with a marking type per stretch of boundary. The model wants line strings shared
between the lanelets they bound (once each, so that a border is not counted or matched twice)
and one type per line. :class:`LaneMapBuilder` does both: a boundary equal to one already seen
(to :data:`SAME_LINE_M`, either way round) is that line, and a lane whose boundary changes type
is cut into consecutive lanelets where it does.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .model import VISIBLE_BORDER_TYPES, HdMap, Lanelet, LineString, TrafficLight, TrafficLightRule

SAME_LINE_M = 0.02       # m: two boundaries whose points all agree this well are one line
_CELL_M = 1.0


@dataclass(frozen=True)
class LineKind:
    """What a stretch of boundary is, as Lanelet2 tags: ``type``, ``subtype``, other tags."""

    type: str
    subtype: str = ""
    tags: tuple[tuple[str, str], ...] = ()

    @property
    def visible(self) -> bool:
        return self.type in VISIBLE_BORDER_TYPES


VIRTUAL = LineKind("virtual")


def arc_length(P: np.ndarray) -> np.ndarray:
    """(M,) cumulative length along a polyline (M,3), 0 at the first point."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])


def cut_polyline(P: np.ndarray, f0: float, f1: float) -> np.ndarray:
    """The part (K,3) of a polyline (M,3) between fractions ``f0 < f1`` of its length, with
    interpolated ends and the vertices in between."""
    s = arc_length(P)
    if s[-1] <= 0 or (f0 <= 0 and f1 >= 1):
        return P.copy()
    a, b = f0 * s[-1], f1 * s[-1]
    inner = P[(s > a + 1e-9) & (s < b - 1e-9)]
    ends = [np.array([np.interp(v, s, P[:, k]) for k in range(3)]) for v in (a, b)]
    return np.vstack([ends[0], inner, ends[1]])


def runs_from_distances(length: float, kinds: list[LineKind], change_at_m: list[float]) -> list[tuple[float, LineKind]]:
    """Runs ``[(fraction where it ends, kind), ...]`` of a boundary of ``length`` m whose kind is
    ``kinds[0]`` up to ``change_at_m[0]`` m along it, then ``kinds[1]``, …; the last run ends at 1.
    No kind: one virtual run."""
    if not kinds:
        return [(1.0, VIRTUAL)]
    n = min(len(change_at_m), len(kinds) - 1)
    ends = [min(1.0, max(0.0, d / length)) if length > 0 else 1.0 for d in change_at_m[:n]] + [1.0]
    runs: list[tuple[float, LineKind]] = []
    prev = 0.0
    for end, kind in zip(ends, kinds):
        end = max(end, prev)
        if runs and runs[-1][1] == kind:
            runs[-1] = (end, kind)
        elif end > prev + 1e-9:
            runs.append((end, kind))
        prev = end
    return runs or [(1.0, kinds[0])]


def _kind_at(runs: list[tuple[float, LineKind]], f: float) -> LineKind:
    for end, kind in runs:
        if f < end:
            return kind
    return runs[-1][1]


@dataclass
class _Line:
    points: np.ndarray
    kind: LineKind


@dataclass
class LaneMapBuilder:
    """Collects lanes, lights and rules; :meth:`build` makes the :class:`HdMap`.

    Args:
        reserved: ids the caller uses for lanelets, lights or rules (new ids start above them).
    """

    reserved: set[int] = field(default_factory=set)
    lines: dict[int, _Line] = field(default_factory=dict)
    lanelets: dict[int, Lanelet] = field(default_factory=dict)
    lights: dict[int, TrafficLight] = field(default_factory=dict)
    rules: dict[int, TrafficLightRule] = field(default_factory=dict)
    _cells: dict[tuple[int, int], list[int]] = field(default_factory=dict)
    _next: int = 0

    def new_id(self) -> int:
        """A fresh id above every reserved and every given one."""
        self._next = max(self._next, max(self.reserved, default=0) + 1)
        while self._next in self.reserved:
            self._next += 1
        i = self._next
        self._next += 1
        self.reserved.add(i)
        return i

    @staticmethod
    def _cell(p) -> tuple[int, int]:
        return int(np.floor(p[0] / _CELL_M)), int(np.floor(p[1] / _CELL_M))

    def line(self, P: np.ndarray, kind: LineKind) -> tuple[int, bool]:
        """Id of the line with points ``P`` (M,3) and whether ``P`` runs against it. A line
        already seen (either way round) is reused; a painted or curb kind wins over virtual."""
        P = np.asarray(P, dtype=float)
        cx, cy = self._cell(P[0])
        seen = set()
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for lid in self._cells.get((cx + dx, cy + dy), ()):
                    if lid in seen:
                        continue
                    seen.add(lid)
                    L = self.lines[lid]
                    if L.points.shape != P.shape:
                        continue
                    for inverted, Q in ((False, L.points), (True, L.points[::-1])):
                        if np.max(np.abs(Q - P)) <= SAME_LINE_M:
                            if kind.visible and not L.kind.visible:
                                L.kind = kind
                            return lid, inverted
        lid = self.new_id()
        self.lines[lid] = _Line(P.copy(), kind)
        for end in (P[0], P[-1]):
            self._cells.setdefault(self._cell(end), [])
            if lid not in self._cells[self._cell(end)]:
                self._cells[self._cell(end)].append(lid)
        return lid, False

    def free_line(self, P: np.ndarray, kind: LineKind, id_: int | None = None) -> int:
        """A line never merged with another (a stop line, an empty bound), under ``id_`` (one of
        the reserved ids) or a new id."""
        lid = self.new_id() if id_ is None else int(id_)
        self.lines[lid] = _Line(np.asarray(P, dtype=float).copy(), kind)
        return lid

    def add_lane(self, lane_id: int, left: np.ndarray, left_runs, right: np.ndarray, right_runs,
                 subtype: str = "road", regulatory: tuple[int, ...] = (), attributes=None) -> list[int]:
        """Add a lane (boundaries (M,3) in its direction, each with its runs of kinds, see
        :func:`runs_from_distances`) as one lanelet per stretch where both kinds hold; the first
        keeps ``lane_id``. Returns the lanelet ids in driving order."""
        cuts = sorted({0.0, 1.0} | {f for f, _ in left_runs[:-1]} | {f for f, _ in right_runs[:-1]})
        ids = []
        for f0, f1 in zip(cuts[:-1], cuts[1:]):
            if f1 - f0 < 1e-9:
                continue
            mid = 0.5 * (f0 + f1)
            lpts, rpts = cut_polyline(left, f0, f1), cut_polyline(right, f0, f1)
            lid, linv = self.line(lpts, _kind_at(left_runs, mid))
            rid, rinv = self.line(rpts, _kind_at(right_runs, mid))
            ll_id = lane_id if not ids else self.new_id()
            attrs = dict(attributes or {})
            if ids:
                attrs["part_of"] = str(lane_id)
            self.lanelets[ll_id] = Lanelet(ll_id, lid, rid, subtype, linv, rinv, regulatory, attrs)
            ids.append(ll_id)
        return ids

    def build(self, origin) -> HdMap:
        lines = {i: LineString(i, L.points, L.kind.type, L.kind.subtype, dict(L.kind.tags))
                 for i, L in self.lines.items()}
        return HdMap(origin=origin, lines=lines, lanelets=dict(self.lanelets),
                     traffic_lights=dict(self.lights), rules=dict(self.rules))
