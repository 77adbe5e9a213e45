"""The lane graph of a map (successors, lane-change neighbours, centre lines) from Lanelet2's
routing graph, so that generated and real maps are driven the same way."""

from __future__ import annotations

import numpy as np

from ..maps import HdMap, to_lanelet2_map


class LaneGraph:
    """Road lanelets of ``hd`` and how a car may move between them (German vehicle rules)."""

    def __init__(self, hd: HdMap):
        import lanelet2
        from lanelet2.traffic_rules import Locations, Participants

        self.map = hd
        self._lmap = to_lanelet2_map(hd)
        rules = lanelet2.traffic_rules.create(Locations.Germany, Participants.Vehicle)
        self._graph = lanelet2.routing.RoutingGraph(self._lmap, rules)
        self._ll = {ll.id: ll for ll in self._lmap.laneletLayer if ll.id in hd.lanelets
                    and hd.lanelets[ll.id].is_road}
        self._succ: dict[int, tuple[int, ...]] = {}
        self._centre: dict[int, np.ndarray] = {}

    @property
    def lanelet_ids(self) -> list[int]:
        return sorted(self._ll)

    def successors(self, lanelet_id: int) -> tuple[int, ...]:
        """Road lanelets that follow ``lanelet_id`` (sorted ids)."""
        if lanelet_id not in self._succ:
            self._succ[lanelet_id] = tuple(sorted(
                x.id for x in self._graph.following(self._ll[lanelet_id]) if x.id in self._ll))
        return self._succ[lanelet_id]

    def neighbour(self, lanelet_id: int, side: str) -> int | None:
        """Lane-change neighbour on ``side`` ('left' or 'right'), same direction, or None."""
        ll = self._ll[lanelet_id]
        n = self._graph.left(ll) if side == "left" else self._graph.right(ll)
        return n.id if n is not None and n.id in self._ll else None

    def centerline(self, lanelet_id: int) -> np.ndarray:
        """(M,3) centre line in driving direction."""
        c = self._centre.get(lanelet_id)
        if c is None:
            c = np.array([(p.x, p.y, p.z) for p in self._ll[lanelet_id].centerline])
            self._centre[lanelet_id] = c
        return c
