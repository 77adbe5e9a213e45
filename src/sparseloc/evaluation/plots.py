"""Figures of the evaluation (matplotlib, written as PNG)."""

from __future__ import annotations

import numpy as np


def plot_errors_along(path, distance: np.ndarray, curves: dict, title: str = "") -> None:
    """Lateral, longitudinal and yaw error along the drive, one line per method.

    Args:
        distance: (N,) metres driven at each frame.
        curves: name -> PoseError (fields (N,) arrays), e.g. {"D+": err, "odometry": err}.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(11, 7), sharex=True)
    for name, e in curves.items():
        axes[0].plot(distance, e.lat, lw=0.8, label=name)
        axes[1].plot(distance, e.lon, lw=0.8, label=name)
        axes[2].plot(distance, np.degrees(e.yaw), lw=0.8, label=name)
    for ax, lab in zip(axes, ("lateral [m]", "longitudinal [m]", "yaw [deg]")):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
        ax.axhline(0, color="k", lw=0.5)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("distance driven [m]")
    if title:
        axes[0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
