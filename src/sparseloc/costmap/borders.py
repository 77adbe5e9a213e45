"""Lane-border images: from the uncertainty (Otsu, for D+) and from the arg-max labels (for D).

Masks are uint8 images with 255 = set, 0 = not set (OpenCV's convention), so that they feed
``cv2.distanceTransform`` without conversion.
"""

from __future__ import annotations

import cv2
import numpy as np

_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


def otsu_uint8(img: np.ndarray) -> tuple[int, np.ndarray]:
    """Otsu's threshold of a uint8 image (OpenCV).

    The threshold t maximises the between-class variance of {values <= t} and {values > t}.

    Args:
        img: (H,W) uint8.
    Returns:
        t, and the (H,W) uint8 mask of pixels > t (255).
    """
    t, mask = cv2.threshold(img, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    return int(t), mask


def uncertainty_to_uint8(u: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Map u affinely onto 0..255 (its min to 0, its max to 255, rounded).

    Otsu's criterion is invariant to an affine change of the values, so this only sets the
    histogram's resolution: 256 bins over the range the frame actually uses.

    Args:
        u: (H,W) float32, finite.
    Returns:
        (H,W) uint8, and (lo, hi) the range mapped (hi == lo for a constant image: all zeros).
    """
    lo, hi, _, _ = cv2.minMaxLoc(u)
    if not hi > lo:
        return np.zeros(u.shape, np.uint8), float(lo), float(hi)
    alpha = 255.0 / (hi - lo)
    return cv2.convertScaleAbs(u, alpha=alpha, beta=-lo * alpha), float(lo), float(hi)


def ridges(u: np.ndarray, width: int) -> np.ndarray:
    """White top-hat of u: u minus its grey opening with a ``width``×``width`` disc.

    What is left is the bright structure narrower than the disc (the thin ridges of u along
    class borders) standing above its surroundings; plateaus wider than the disc (a whole lane
    the network is unsure of) drop to ~0. ``width`` < 3 returns u unchanged.

    Args:
        u: (H,W) float32.
        width: disc diameter in pixels (made odd).
    Returns:
        (H,W) float32 ≥ 0 (or u itself).
    """
    if width < 3:
        return u
    k = int(width) | 1
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    return cv2.morphologyEx(u, cv2.MORPH_TOPHAT, disc, borderType=cv2.BORDER_REPLICATE)


def uncertainty_borders(u: np.ndarray, lane_prob: np.ndarray,
                        lane_prob_min: float, ridge_width: int = 0) -> tuple[np.ndarray, float]:
    """D+ border image: Otsu-high uncertainty on lane pixels (the paper (§3), step 1).

    Args:
        u: (H,W) float32 uncertainty K/S.
        lane_prob: (H,W) float32 P(direct) + P(alternative).
        lane_prob_min: pixels with lane_prob below this are non-lane and dropped.
        ridge_width: when ≥ 3, Otsu runs on :func:`ridges` of u (disc of this diameter, px)
            instead of u itself, so that broad regions of high u do not become "borders".
    Returns:
        border (H,W) uint8 (255 = border), and the Otsu threshold in units of u (of its ridges
        with ``ridge_width``; inf when constant: nothing is "high", no border).
    """
    u = ridges(u, ridge_width)
    u8, lo, hi = uncertainty_to_uint8(u)
    if not hi > lo:
        return np.zeros(u.shape, np.uint8), float("inf")
    t8, high = otsu_uint8(u8)
    lane = cv2.compare(lane_prob, float(lane_prob_min), cv2.CMP_GE)
    threshold = lo + (t8 + 0.5) * (hi - lo) / 255.0     # u8 > t8  <=>  u above about this
    return cv2.bitwise_and(high, lane), threshold


def argmax_labels(probs: np.ndarray) -> np.ndarray:
    """Arg-max class of 3-class probabilities (ties go to the lower index, as ``np.argmax``).

    Args:
        probs: (3,H,W) float32.
    Returns:
        (H,W) uint8 labels in {0, 1, 2}.
    """
    p0, p1, p2 = probs
    is0 = cv2.bitwise_and(cv2.compare(p0, p1, cv2.CMP_GE), cv2.compare(p0, p2, cv2.CMP_GE))
    is1 = cv2.bitwise_and(cv2.bitwise_not(is0), cv2.compare(p1, p2, cv2.CMP_GE))
    return (2 - (is0 & 2) - (is1 & 1)).astype(np.uint8)


def label_borders(labels: np.ndarray, lane_classes: tuple[int, ...] = (0, 1),
                  num_classes: int = 3) -> np.ndarray:
    """D border image: pixels with a 4-neighbour of another label, on edges touching a lane class.

    Both pixels of a differing pair are marked, so the two-pixel-wide border is centred on the
    true class edge (half-way between them) and the distance transform is not biased to one side.
    With the three BDD100K classes every label change touches a lane class (background is the
    only non-lane class); with more non-lane classes, pixels not next to (or on) a lane pixel are
    dropped, which removes exactly the edges between two non-lane classes.

    Args:
        labels: (H,W) uint8 in 0..num_classes-1.
        lane_classes: the labels that count as lane.
        num_classes: number of labels.
    Returns:
        (H,W) uint8, 255 = border.
    """
    lab = np.ascontiguousarray(labels, dtype=np.uint8)
    grad = cv2.morphologyEx(lab, cv2.MORPH_GRADIENT, _CROSS, borderType=cv2.BORDER_REPLICATE)
    border = cv2.compare(grad, 0, cv2.CMP_GT)
    if num_classes - len(set(lane_classes)) > 1:
        lane = np.isin(lab, lane_classes).astype(np.uint8) * 255
        border = cv2.bitwise_and(border, cv2.dilate(lane, _CROSS, borderType=cv2.BORDER_REPLICATE))
    return border
