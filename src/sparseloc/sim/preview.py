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


def overlay_labels(image: np.ndarray, drivable: np.ndarray | None, boxes=(), alpha: float = 0.35) -> np.ndarray:
    """Image (H,W,3) RGB with direct drivable tinted blue, alternative red, and light boxes."""
    import cv2

    out = image.astype(np.float32).copy()
    if drivable is not None:
        for cls, color in ((0, (40, 90, 255)), (1, (255, 50, 50))):
            m = drivable == cls
            out[m] = (1 - alpha) * out[m] + alpha * np.array(color, np.float32)
    out = out.clip(0, 255).astype(np.uint8)
    for b in boxes:
        x1, y1, x2, y2 = (int(round(v)) for v in b[:4])
        cv2.rectangle(out, (x1, y1), (x2, y2), (255, 230, 0), 1)
    return out


def _sheet(frames, titles, topdown, out_path, ncols: int = 3):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(frames)
    rows = int(np.ceil(n / ncols))
    extra = 1 if topdown is not None else 0
    fig = plt.figure(figsize=(5.2 * ncols + 6.5 * extra, 3.1 * max(rows, 2)))
    gs = fig.add_gridspec(max(rows, 2), ncols + 2 * extra)
    for i, (img, t) in enumerate(zip(frames, titles)):
        ax = fig.add_subplot(gs[i // ncols, i % ncols])
        ax.imshow(img)
        ax.set_title(t, fontsize=8)
        ax.axis("off")
    if topdown is not None:
        ax = fig.add_subplot(gs[:, ncols:])
        topdown(ax)
    fig.tight_layout()
    fig.savefig(out_path, dpi=100)
    plt.close(fig)


def preview_dataset(root, out_path, n: int = 9) -> str:
    """Contact sheet of a simulated drive (Lyft layout, with its map and route) or of a
    BDD100K-layout perception set (train frames and val frames). Returns what it showed."""
    import json
    from pathlib import Path

    import cv2

    from ..errors import InputError

    root = Path(root)
    if (root / "data").is_dir():
        from ..datasets import read_lyft_sequence
        from ..maps import read_lanelet2

        seq = read_lyft_sequence(root)
        idx = np.linspace(0, len(seq) - 1, n).round().astype(int)
        gt = root / "groundtruth"
        lights = json.loads((gt / "lights.json").read_text()) if (gt / "lights.json").exists() else None
        frames, titles = [], []
        for k in idx:
            img = cv2.cvtColor(cv2.imread(str(seq.images[k])), cv2.COLOR_BGR2RGB)
            lab_path = gt / "drivable" / f"{k:06d}.png"
            lab = cv2.imread(str(lab_path), cv2.IMREAD_UNCHANGED) if lab_path.exists() else None
            boxes = [lb["box"] for lb in lights[k]["lights"]] if lights else []
            frames.append(overlay_labels(img, lab, boxes))
            titles.append(f"frame {k}  t={seq.timestamps[k] - seq.timestamps[0]:.1f} s  scene {seq.scene[k]}")
        hd = read_lanelet2(seq.map_path, seq.map_origin) if seq.map_path else None

        def topdown(ax):
            if hd is not None:
                route = seq.T_world_vehicle[:, :2, 3] if seq.T_world_vehicle is not None else None
                draw_topdown(ax, hd, None, route, title=f"{root.name}: map and route")
        _sheet(frames, titles, topdown if hd is not None else None, out_path)
        return f"{len(frames)} frames of a {len(seq)}-frame drive with its map and route"
    if (root / "images" / "100k").is_dir():
        from ..datasets import Bdd100kSet

        frames, titles = [], []
        for split in ("train", "val"):
            try:
                ds = Bdd100kSet(root, split)
            except InputError:
                continue
            for i in np.linspace(0, len(ds) - 1, max(1, n // 2)).round().astype(int):
                s = ds[i]
                frames.append(overlay_labels(ds.load_image(i), ds.load_drivable(i), s.boxes))
                titles.append(f"{split}: {s.name}")
        if not frames:
            raise InputError(root, "no BDD100K split with images and labels found")
        _sheet(frames, titles, None, out_path)
        return f"{len(frames)} frames of a BDD100K-layout perception set"
    raise InputError(root, "neither a Lyft-format drive (data/) nor a BDD100K-layout set (images/100k/)")
