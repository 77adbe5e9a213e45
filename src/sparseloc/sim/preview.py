"""Pictures of simulated data: a top-down map with the route, and contact sheets of frames."""

from __future__ import annotations

import numpy as np

GROUND_COLORS = {"grass": "#b9d3a5", "sidewalk": "#d0cdc6", "road": "#6e6e70", "parking": "#7d7b78",
                 "crosswalk": "#e8e8e8", "parking_bay": "#f0f0f0"}
KIND_COLORS = {"solid": "#ffffff", "dashed": "#ffe066", "double": "#ff9f1c", "curb": "#1f77b4",
               "road_border": "#9467bd", "barrier": "#8c564b"}


def draw_topdown(ax, hd, world=None, route_xy: np.ndarray | None = None, title: str = "") -> None:
    """Draw a map (and the world's ground, buildings and trees if given) on a matplotlib axis."""
    from matplotlib.patches import Polygon

    if world is not None:
        for g in world.ground:
            ax.add_patch(Polygon(g.polygon, closed=True, fc=GROUND_COLORS.get(g.kind, "#999999"),
                                 ec="none", zorder=1))
        for b in world.boxes:
            if b.kind in ("building", "car"):
                c = b.corners()[:4, :2]
                ax.add_patch(Polygon(c, closed=True, fc=np.array(b.color) / 255.0, ec="k", lw=0.2,
                                     zorder=3))
        if world.trees:
            t = np.array([tr.base[:2] for tr in world.trees])
            ax.scatter(t[:, 0], t[:, 1], s=6, c="#2e6b2e", zorder=4, linewidths=0)
    seen = set()
    for ls in hd.lane_borders:
        lab = ls.kind if ls.kind not in seen else None
        seen.add(ls.kind)
        ax.plot(ls.points[:, 0], ls.points[:, 1], color=KIND_COLORS.get(ls.kind, "k"), lw=0.7,
                zorder=5, label=lab)
    if hd.traffic_lights:
        c = np.array([t.center for t in hd.traffic_lights.values()])
        f = np.array([t.facing for t in hd.traffic_lights.values()])
        ax.quiver(c[:, 0], c[:, 1], f[:, 0], f[:, 1], color="#d62728", scale=40, width=0.004, zorder=6)
        ax.scatter(c[:, 0], c[:, 1], s=10, c="#d62728", zorder=6, label="traffic light")
    if route_xy is not None and len(route_xy):
        ax.plot(route_xy[:, 0], route_xy[:, 1], color="#00c853", lw=1.6, zorder=7, label="route")
        ax.scatter(route_xy[:1, 0], route_xy[:1, 1], marker="o", s=40, c="#00c853", zorder=8)
    ax.set_aspect("equal")
    ax.set_facecolor("#b9d3a5" if world is not None else "white")
    ax.legend(loc="upper right", fontsize=6, framealpha=0.8)
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    if title:
        ax.set_title(title, fontsize=9)
    ax.autoscale_view()
