"""Traffic-light cycles: which lamp is lit at time t, for generated and real maps alike."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..maps import HdMap

GREEN, YELLOW, RED = "G", "Y", "R"


@dataclass(frozen=True)
class Cycle:
    """Fixed-time cycle: green for ``green`` s, yellow for ``yellow`` s, red for the rest."""

    period: float
    green: float
    yellow: float
    offset: float

    def state(self, t: float) -> str:
        phase = (t + self.offset) % self.period
        if phase < self.green:
            return GREEN
        return YELLOW if phase < self.green + self.yellow else RED


class SignalPlan:
    """A cycle per traffic-light rule; approaches of one intersection alternate.

    Rules whose lights lie within ``cluster_m`` of each other form one intersection; their
    approaches whose facing is closer to the x axis get green while the others get red.
    """

    def __init__(self, hd: HdMap, seed: int = 0, cluster_m: float = 40.0):
        rng = np.random.default_rng(seed)
        self.rule_of_light: dict[int, int] = {}
        self.cycles: dict[int, Cycle] = {}
        rules = sorted(hd.rules.values(), key=lambda r: r.id)
        centres = {r.id: np.mean([hd.traffic_lights[t].center for t in r.lights], axis=0)
                   for r in rules if r.lights}
        cluster_offset: list[tuple[np.ndarray, float, float]] = []
        for r in rules:
            if not r.lights:
                continue
            c = centres[r.id]
            for pos, period, off in cluster_offset:
                if np.linalg.norm(pos[:2] - c[:2]) < cluster_m:
                    break
            else:
                period, off = float(rng.uniform(40, 70)), float(rng.uniform(0, 70))
                cluster_offset.append((c, period, off))
            f = hd.traffic_lights[r.lights[0]].facing
            along_x = abs(f[0]) >= abs(f[1])
            half = period / 2.0
            self.cycles[r.id] = Cycle(period, half - 3.0, 3.0, off + (0.0 if along_x else half))
            for t in r.lights:
                self.rule_of_light[t] = r.id

    def rule_state(self, rule_id: int, t: float) -> str:
        return self.cycles[rule_id].state(t)

    def light_states(self, t: float) -> dict[int, str]:
        """Lit lamp of every light at time ``t``."""
        return {tid: self.cycles[r].state(t) for tid, r in self.rule_of_light.items()}
