"""The calibration figure (Petek et al. 2022, §2): accuracy vs. predicted probability for the semantic head and
RMSE vs. root mean variance for the box coordinates, both against y = x (matplotlib, PNG)."""

from __future__ import annotations

import math

import numpy as np


def plot_calibration(path, reliability, box_calibration, ece: float, ence: float, title: str = "") -> None:
    """Write the two-panel calibration plot.

    Args:
        path: PNG file to write.
        reliability: per probability bin ``edges`` (J+1,), ``confidence`` (J,) mean top-class
            probability, ``accuracy`` (J,), ``count`` (J,) (NaN where empty), e.g.
            :class:`sparseloc.perception.validation.ReliabilityBins`.
        box_calibration: per σ bin ``rmv`` (J,) root mean variance [px], ``rmse`` (J,) [px],
            ``count`` (J,), e.g. :class:`sparseloc.perception.validation.BoxCalibrationBins`.
        ece, ence: fractions, shown in percent in the panel titles (NaN: "n/a").
        title: figure title.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4.6))

    edges = np.asarray(reliability.edges, dtype=float)
    acc = np.asarray(reliability.accuracy, dtype=float)
    conf = np.asarray(reliability.confidence, dtype=float)
    full = np.asarray(reliability.count) > 0
    lo, width = edges[:-1], np.diff(edges)
    left.bar(lo[full], acc[full], width=width[full], align="edge", color="tab:blue", alpha=0.75,
             edgecolor="k", linewidth=0.5, label="accuracy")
    left.bar(lo[full], conf[full] - acc[full], bottom=acc[full], width=width[full], align="edge",
             color="tab:red", alpha=0.25, edgecolor="tab:red", linewidth=0.5, label="gap to confidence")
    left.plot([0, 1], [0, 1], "k--", lw=1, label="y = x")
    left.set_xlim(0, 1)
    left.set_ylim(0, 1)
    left.set_xlabel("predicted probability (top class)")
    left.set_ylabel("accuracy")
    left.set_title(f"semantic: ECE {_pct(ece)}")
    left.legend(loc="upper left", fontsize=8)
    left.grid(alpha=0.3)

    rmv = np.asarray(box_calibration.rmv, dtype=float)
    rmse = np.asarray(box_calibration.rmse, dtype=float)
    ok = (np.asarray(box_calibration.count) > 0) & np.isfinite(rmv) & np.isfinite(rmse)
    hi = float(max(rmv[ok].max(), rmse[ok].max())) * 1.05 if ok.any() else 1.0
    right.plot([0, hi], [0, hi], "k--", lw=1, label="y = x")
    if ok.any():
        right.plot(rmv[ok], rmse[ok], "o-", color="tab:orange", ms=4, label="per σ bin")
    else:
        right.text(0.5 * hi, 0.5 * hi, "no matched boxes", ha="center", va="center")
    right.set_xlim(0, hi)
    right.set_ylim(0, hi)
    right.set_xlabel("RMV, root mean variance [px]")
    right.set_ylabel("RMSE [px]")
    right.set_title(f"boxes: ENCE {_pct(ence)}")
    right.legend(loc="upper left", fontsize=8)
    right.grid(alpha=0.3)

    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _pct(x: float) -> str:
    return f"{100.0 * x:.1f} %" if x is not None and math.isfinite(x) else "n/a"
