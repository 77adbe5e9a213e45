"""The paper's qualitative figures (Petek et al. 2022, §7): the map reprojected over camera frames, and the
softmax twin's probabilities and borders beside the evidential network's."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..costmap import argmax_labels, build_costmap
from ..geometry import PinholeCamera
from ..maps import MapIndex
from ..observation import PerceptionOutput

DIRECT_RGB = np.array([0.15, 0.35, 1.0])
ALTERNATIVE_RGB = np.array([1.0, 0.15, 0.1])


@dataclass(frozen=True)
class FramePanel:
    """One frame of the reprojection figure.

    Attributes:
        image: (H,W,3) uint8 RGB camera image.
        perception: the network's output for it.
        T_world_vehicle: (4,4) pose the map is drawn with (the estimate).
        title: caption.
    """

    image: np.ndarray
    perception: PerceptionOutput
    T_world_vehicle: np.ndarray
    title: str = ""


def tint(image: np.ndarray, perception: PerceptionOutput, alpha: float = 0.45) -> np.ndarray:
    """(H,W,3) float RGB in [0,1]: the image tinted blue by P(direct), red by P(alternative)."""
    img = np.asarray(image, dtype=float) / 255.0
    p = perception.probs
    out = img * (1 - alpha * (p[0] + p[1]))[..., None]
    out += alpha * (p[0][..., None] * DIRECT_RGB + p[1][..., None] * ALTERNATIVE_RGB)
    return np.clip(out, 0, 1)


def edge_widths(variance: np.ndarray, lo: float = 0.6, hi: float = 6.0) -> np.ndarray:
    """Line widths (points) for box edges: proportional to the predicted std (px), clipped."""
    return np.clip(np.sqrt(np.maximum(np.asarray(variance, dtype=float), 0.0)), lo, hi)


def plot_reprojection(path: str | Path, panels: list[FramePanel], index: MapIndex, camera: PinholeCamera,
                      max_range: float = 60.0, columns: int = 2) -> None:
    """Map reprojected over frames: direct drivable blue, alternative red, the map's lane-border
    points green (projected with the panel's pose), traffic-light boxes with each edge's line
    width the predicted standard deviation of that coordinate (px)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(panels)
    cols = min(columns, max(n, 1))
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(6.4 * cols, 3.8 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, pan in zip(axes.ravel(), panels):
        ax.imshow(tint(pan.image, pan.perception))
        vis = index.visible(pan.T_world_vehicle, camera, max_range=max_range)
        if len(vis.uv):
            ax.scatter(vis.uv[:, 0], vis.uv[:, 1], s=1.5, c="lime", linewidths=0)
        d = pan.perception.detections
        w = edge_widths(d.variance)
        for b, lw in zip(d.boxes, w):
            x0, y0, x1, y1 = b
            ax.plot([x0, x0], [y0, y1], color="yellow", lw=lw[0])
            ax.plot([x1, x1], [y0, y1], color="yellow", lw=lw[2])
            ax.plot([x0, x1], [y0, y0], color="yellow", lw=lw[1])
            ax.plot([x0, x1], [y1, y1], color="yellow", lw=lw[3])
        ax.set_xlim(0, camera.width)
        ax.set_ylim(camera.height, 0)
        ax.set_title(pan.title, fontsize=9)
    fig.suptitle("map reprojected with the estimated pose: direct (blue), alternative (red), "
                 "map borders (green), light-box edge width = predicted std", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_softmax_vs_evidential(path: str | Path, images: list[np.ndarray], softmax: list[PerceptionOutput],
                               evidential: list[PerceptionOutput]) -> None:
    """Per row (one frame): the image; the softmax twin's max probability with its arg-max
    borders (the "D" borders); the evidential network's max probability; its uncertainty
    u = K/S with the borders the "D+" cost map extracts from it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(images)
    fig, axes = plt.subplots(n, 4, figsize=(17, 2.9 * n), squeeze=False)
    for r, (img, s, e) in enumerate(zip(images, softmax, evidential)):
        d = build_costmap(s, "d").border
        dp = build_costmap(e, "d+").border
        cols = [
            (img, None, "image"),
            (s.probs.max(axis=0), d, "softmax twin: max probability, arg-max borders (D)"),
            (e.probs.max(axis=0), build_costmap(e, "d").border, "evidential: max probability, arg-max borders"),
            (e.uncertainty, dp, "evidential: uncertainty u = K/S, borders used by D+"),
        ]
        for c, (a, border, title) in enumerate(cols):
            ax = axes[r, c]
            ax.axis("off")
            if a.ndim == 3:
                ax.imshow(a)
            else:
                ax.imshow(a, cmap="viridis", vmin=0, vmax=1)
                if border is not None:
                    ys, xs = np.nonzero(border)
                    sx = a.shape[1] / border.shape[1]
                    sy = a.shape[0] / border.shape[0]
                    ax.scatter((xs + 0.5) * sx - 0.5, (ys + 0.5) * sy - 0.5, s=0.4, c="red", linewidths=0)
            if r == 0:
                ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def border_fragments(border: np.ndarray) -> int:
    """Number of 8-connected pieces of a border mask (a clean border has few, long pieces)."""
    import cv2

    n, _ = cv2.connectedComponents(np.asarray(border, dtype=np.uint8), connectivity=8)
    return int(n - 1)


__all__ = ["FramePanel", "argmax_labels", "border_fragments", "edge_widths", "plot_reprojection",
           "plot_softmax_vs_evidential", "tint"]
