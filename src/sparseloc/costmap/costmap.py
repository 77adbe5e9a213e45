"""Differentiable lane-border cost maps from one frame's perception (Petek et al. 2022, §3).

``D+`` (:func:`costmap_dplus`, the paper's C_unc):

1. Border image: pixels whose uncertainty ridge (u minus its grey opening with a disc of
   ``ridge_width``: the thin bright lines of u, not its broad plateaus) is above Otsu's threshold
   of the frame's ridges (:func:`~sparseloc.costmap.borders.uncertainty_borders`), and that are
   lane pixels, P(direct) + P(alternative) >= ``lane_prob_min``. ``ridge_width = 0``: Otsu on u.
2. C_s = Euclidean distance to the nearest border pixel (``cv2.distanceTransform``, DIST_L2,
   DIST_MASK_PRECISE), in full-resolution pixels, capped at ``cap``.
3. Combined with the probabilities (``combine``; the paper does not say how):

   - ``"dist"``: C = C_s.
   - ``"dist_conf"``: C = min(cap, (C_s + δ) · (1 − û)), û = (u − min u) / (max u − min u) the
     frame-normalised uncertainty, δ = ``conf_offset`` (default 0). The confidence weight 1 − û
     falls toward the borders, so the V of the distance becomes a rounded U: the cost falls
     smoothly into the border and flattens near it. With δ = 0 the Otsu band itself stays flat
     at 0; δ > 0 adds a slope δ·(1 − û) inside it toward the ridge of u (the border's centre
     line), at the price of a floor of about δ right next to the ridge. Far from borders u is
     low and C ≈ cap; in low-evidence blobs (shadows, glare) the far-field cost stays below cap.
   - ``"dist_plus_prob"``: C = min(cap, C_s + λ·cap·g), g = (max_k p_k − 1/K) / (1 − 1/K) in
     [0, 1], λ = ``prob_weight``. g is 0 where the classes are equally likely (on the borders) and
     1 inside confident segments, so it adds a slope of about λ·cap over the few pixels where the
     evidence recovers, pointing at the border centre line, and leaves the far field at cap.

4. A light Gaussian blur (``smooth_sigma`` full-resolution pixels) of the final cost, so that
   bicubic gradients are not noisy, then padding that ramps continuously to ``cap`` off-image.
   The blur rounds the V at a thin border, lifting its minimum by about 0.8·σ (E|X| of a normal);
   the minimum stays where it was. Bicubic (Catmull-Rom) sampling may overshoot ``cap`` by up
   to ~1 % where the ramp or the cap's kink ends, and is clamped at 0 below (:meth:`CostMap.sample`).

``D`` (:func:`costmap_d`, the Pauls et al. baseline): border = pixels where the arg-max label
changes (both pixels of each differing 4-neighbour pair, so the band is centred on the edge),
C = capped distance, same blur, padding and sampling as D+. ``combine`` does not apply.

Resolution: the map is built at ``scale`` × the image size (``scale = 0.5``: half); the
probabilities are area-averaged down to it, the uncertainty is max-pooled (its thin border
ridges survive, and Otsu at the coarse scale still separates borders rather than broad
low-evidence blobs). Distances, ``cap``, ``smooth_sigma`` and every coordinate in and out stay in
full-resolution pixels (u right, v down, pixel centres at integers).

Speed (640×360, one core; ``benchmarks/bench_costmap.py``): the exact distance transform alone
takes 2–3 ms at full resolution (it runs on the borders' bounding box grown by the cap only), so
the 2 ms budget (build + 1000 samples) needs ``scale = 0.5``: about 1.5–1.8 ms there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np

from ..observation import NUM_CLASSES, PerceptionOutput
from .bicubic import pad_to_constant, pad_width, sample_bicubic
from .borders import argmax_labels, label_borders, uncertainty_borders

COMBINE_MODES = ("dist", "dist_conf", "dist_plus_prob")
KINDS = ("d+", "d")


@dataclass(frozen=True)
class CostMapConfig:
    """How a cost map is built. Lengths are in full-resolution pixels.

    Attributes:
        cap: distance-transform cap; the cost far from borders and outside the image.
        combine: D+ combination of distance and probabilities, one of :data:`COMBINE_MODES`
            (see the module docstring). Default ``"dist"``, chosen by measurement: single-frame
            success at ±0.5 m/±2.5° on oracle perception of a 2.6 km drive (100 frames, 100
            trials each) was 54 % for dist, 53 % for dist_conf and for dist_plus_prob, 43 % for
            D; at ±1.0 m/±7.5°: 19 %, 16 %, 14 % (D: 19 %). The probability terms did not help,
            so the simplest mode stays.
        lane_prob_min: D+ keeps only border pixels with P(direct) + P(alternative) >= this.
        ridge_width: D+ thresholds the ridges of u (white top-hat with a disc this wide, in
            full-resolution px; see :func:`~sparseloc.costmap.borders.ridges`) rather than u.
            Default 0 = Otsu on u itself, as the paper states it. With the shipped network Otsu
            on u marks whole alternative lanes as border and 48 px kept the lane on both tuning
            drives where 0 lost it in two of five starts, but on the held-out drive D+ with 48 px
            left the lane at frame 33 (MAE lat 16.8 m against 0.042 m with 0; docs/backend.md,
            "With the shipped (pretrained Lite0) network"), as 18 px did with the former network
            (MAE lat 23.7 m): where u is flat the ridges vanish. So the default stays 0.
        scale: build resolution as a fraction of the image's, in (0, 1]. Default 0.5: meets
            the 2 ms budget (full resolution takes 3.5–5 ms), costs within ~0.5 px.
        smooth_sigma: Gaussian blur of the final cost (0: none).
        prob_weight: λ of ``"dist_plus_prob"``.
        conf_offset: δ of ``"dist_conf"``.
        outside_ramp: off-image distance over which the cost rises (smoothstep) from the edge
            value to ``cap``.
        precise: exact Euclidean distance (DIST_MASK_PRECISE); False uses OpenCV's 5×5 chamfer
            approximation (about 2 % error, faster).
    """

    cap: float = 20.0
    combine: str = "dist"
    lane_prob_min: float = 0.2
    ridge_width: float = 0.0
    scale: float = 0.5
    smooth_sigma: float = 1.0
    prob_weight: float = 0.05
    conf_offset: float = 0.0
    outside_ramp: float = 12.0
    precise: bool = True

    def __post_init__(self) -> None:
        if self.combine not in COMBINE_MODES:
            raise ValueError(f"cost map: unknown combine {self.combine!r}, expected one of "
                             f"{', '.join(COMBINE_MODES)}")
        if not (math.isfinite(self.cap) and self.cap > 0):
            raise ValueError(f"cost map: cap must be > 0, got {self.cap}")
        if not 0.0 < self.scale <= 1.0:
            raise ValueError(f"cost map: scale must be in (0, 1], got {self.scale}")
        for name in ("smooth_sigma", "prob_weight", "conf_offset", "outside_ramp", "ridge_width"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"cost map: {name} must be finite and >= 0, got {v}")


@dataclass(frozen=True, eq=False)
class CostMap:
    """C(u,v) >= 0 over the image, ~0 on lane borders, rising to ``cap`` away from them; bicubic.

    Build with :func:`costmap_dplus`, :func:`costmap_d` or :func:`costmap_from_array`.

    Attributes:
        grid: (Hs+2P, Ws+2P) float32 cost at build resolution (Ws ≈ scale·width), padded by
            ``pad`` pixels that ramp to ``cap``; values in full-resolution pixels.
        pad: P.
        width, height: image size in full-resolution pixels.
        cap: cost far from borders and everywhere beyond the padding.
        border_grid: (Hs,Ws) bool border image at build resolution.
        kind: "d+", "d" or "array", for diagnostics.
        combine: D+ combination used ("" for others).
    """

    grid: np.ndarray
    pad: int
    width: int
    height: int
    cap: float
    border_grid: np.ndarray = field(repr=False)
    kind: str = "array"
    combine: str = ""

    @property
    def grid_size(self) -> tuple[int, int]:
        """(Ws, Hs): build-resolution image size."""
        return self.grid.shape[1] - 2 * self.pad, self.grid.shape[0] - 2 * self.pad

    @property
    def scale_xy(self) -> tuple[float, float]:
        """(sx, sy) = (Ws / width, Hs / height)."""
        ws, hs = self.grid_size
        return ws / self.width, hs / self.height

    @property
    def cost_grid(self) -> np.ndarray:
        """(Hs,Ws) the cost at the build-resolution pixel centres (a view, no padding)."""
        p = self.pad
        return self.grid[p:self.grid.shape[0] - p, p:self.grid.shape[1] - p]

    @cached_property
    def border(self) -> np.ndarray:
        """(height,width) bool border image at full resolution (nearest-upsampled), for figures."""
        if self.grid_size == (self.width, self.height):
            return self.border_grid
        up = cv2.resize(self.border_grid.astype(np.uint8), (self.width, self.height),
                        interpolation=cv2.INTER_NEAREST)
        return up.astype(bool)

    def sample(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bicubic cost and its analytic gradient at full-resolution pixel positions.

        Continuous with a continuous gradient: off the image the cost ramps to ``cap``; beyond
        the padding it is exactly ``cap`` with zero gradient, as are non-finite points. Keys
        interpolation can dip below the grid's minimum in narrow valleys (by up to ~0.4 px at
        scale 0.5, ~0 at full resolution with the default blur); such values are clamped to 0
        with zero gradient, so C >= 0. The clamp bends the gradient only where C = 0, where
        the least-squares gradient C·∇C is 0 on both sides anyway.

        Args:
            uv: (N,2) pixel positions (u right, v down).
        Returns:
            cost (N,) float64, gradient dC/d(u,v) (N,2) float64.
        """
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        sx, sy = self.scale_xy
        x = (uv[:, 0] + 0.5) * sx - 0.5 + self.pad
        y = (uv[:, 1] + 0.5) * sy - 0.5 + self.pad
        cost, gx, gy = sample_bicubic(self.grid, x, y, self.cap)
        grad = np.stack([gx * sx, gy * sy], axis=1)
        below = cost < 0.0
        if below.any():
            cost[below] = 0.0
            grad[below] = 0.0
        return cost, grad

    def dense(self) -> np.ndarray:
        """(height,width) float64 cost at every full-resolution pixel centre (for figures)."""
        vv, uu = np.mgrid[0:self.height, 0:self.width]
        cost, _ = self.sample(np.stack([uu.ravel(), vv.ravel()], axis=1))
        return cost.reshape(self.height, self.width)


# --------------------------------------------------------------------------- helpers


def _check_finite(name: str, a: np.ndarray) -> None:
    """ValueError if ``a`` (float32, any shape) holds NaN or inf."""
    total = cv2.sumElems(a.reshape(-1, a.shape[-1]))[0]
    if math.isfinite(total):
        return
    bad = int(np.count_nonzero(~np.isfinite(a)))
    if bad:
        raise ValueError(f"cost map: perception {name} has {bad} non-finite values (NaN or inf)")


def _grid_shape(width: int, height: int, scale: float) -> tuple[int, int]:
    return max(1, int(round(width * scale))), max(1, int(round(height * scale)))


def _resize(a: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H,W) float32 -> (Hs,Ws) by area averaging (no-op at the same size)."""
    if (a.shape[1], a.shape[0]) == size:
        return a
    return cv2.resize(a, size, interpolation=cv2.INTER_AREA)


def _maxpool(a: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H,W) float32 -> (Hs,Ws): max over each output pixel's k×k footprint, k = ceil(1/scale).

    For the uncertainty: its border ridges are 1–2 px wide, and averaging would halve them
    (while leaving broad low-evidence blobs as they are), so that Otsu at a coarse scale would
    pick blobs instead of borders. NaN does not survive a max: check finiteness before.
    """
    if (a.shape[1], a.shape[0]) == size:
        return a
    k = int(math.ceil(max(a.shape[1] / size[0], a.shape[0] / size[1]) - 1e-9))
    grown = cv2.dilate(a, np.ones((k, k), np.uint8), anchor=(0, 0),
                       borderType=cv2.BORDER_REPLICATE)
    return cv2.resize(grown, size, interpolation=cv2.INTER_NEAREST)


def _distance(border: np.ndarray, unit: float, cap: float, precise: bool) -> np.ndarray:
    """Capped distance (full-res pixels) to the nearest border pixel.

    Exact, and faster than the plain transform on road frames: only the borders' bounding box
    grown by the cap is transformed (every border pixel lies inside it, so distances there are
    the full image's; everything outside it is farther than the cap).

    Args:
        border: (Hs,Ws) uint8, 255 = border, at least one set.
        unit: full-resolution pixels per grid pixel.
    Returns:
        (Hs,Ws) float32.
    """
    h, w = border.shape
    bx, by, bw, bh = cv2.boundingRect(border)
    m = int(math.ceil(cap / unit)) + 1
    x0, y0, x1, y1 = max(bx - m, 0), max(by - m, 0), min(bx + bw + m, w), min(by + bh + m, h)
    mask = cv2.DIST_MASK_PRECISE if precise else cv2.DIST_MASK_5
    d = cv2.distanceTransform(cv2.bitwise_not(border[y0:y1, x0:x1]), cv2.DIST_L2, mask)
    if unit != 1.0:
        d *= np.float32(unit)
    np.minimum(d, np.float32(cap), out=d)
    if (x0, y0, x1, y1) == (0, 0, w, h):
        return d
    out = np.full((h, w), np.float32(cap), np.float32)
    out[y0:y1, x0:x1] = d
    return out


def _finish(cost: np.ndarray, border: np.ndarray, width: int, height: int, unit: float,
            config: CostMapConfig, kind: str, combine: str) -> CostMap:
    """Blur, pad and wrap a (Hs,Ws) float32 cost in full-res pixel units."""
    sigma = config.smooth_sigma / unit
    if sigma > 0:
        k = 2 * int(math.ceil(2.5 * sigma)) + 1
        cost = cv2.GaussianBlur(cost, (k, k), sigma, borderType=cv2.BORDER_REPLICATE)
    grid, pad = pad_to_constant(cost, config.outside_ramp / unit, config.cap)
    return CostMap(grid, pad, width, height, float(config.cap), border.astype(bool), kind, combine)


def _constant(width: int, height: int, size: tuple[int, int], unit: float,
              config: CostMapConfig, kind: str, combine: str) -> CostMap:
    """No border pixels: cap everywhere, zero gradient."""
    ws, hs = size
    pad = pad_width(config.outside_ramp / unit)
    grid = np.full((hs + 2 * pad, ws + 2 * pad), np.float32(config.cap), np.float32)
    return CostMap(grid, pad, width, height, float(config.cap), np.zeros((hs, ws), bool),
                   kind, combine)


# --------------------------------------------------------------------------- builders


def costmap_dplus(perception: PerceptionOutput, config: CostMapConfig = CostMapConfig()) -> CostMap:
    """Uncertainty cost map C_unc ("D+"): Otsu(u) ∧ lane → distance → combine (module docstring).

    Args:
        perception: probs (3,H,W), uncertainty (H,W), finite.
    Returns:
        the cost map; ``cap`` everywhere when no pixel is a border.
    Raises:
        ValueError: non-finite probabilities or uncertainty.
    """
    width, height = perception.size
    size = _grid_shape(width, height, config.scale)
    unit = 2.0 / (size[0] / width + size[1] / height)      # full-res px per grid px
    probs, u = perception.probs, perception.uncertainty
    need_all = config.combine == "dist_plus_prob"
    if size == (width, height):
        _check_finite("probs", probs)
        lane = cv2.add(probs[0], probs[1])
        planes = tuple(probs) if need_all else ()
    else:   # area averaging propagates NaN/inf, so checking the small images is enough
        planes = tuple(_resize(p, size) for p in (probs if need_all else probs[:2]))
        for p in planes:
            _check_finite("probs", p)
        lane = cv2.add(planes[0], planes[1])
    _check_finite("uncertainty", u)
    u = _maxpool(u, size)

    border, _ = uncertainty_borders(u, lane, config.lane_prob_min, int(round(config.ridge_width / unit)))
    if cv2.countNonZero(border) == 0:
        return _constant(width, height, size, unit, config, "d+", config.combine)
    cost = _distance(border, unit, config.cap, config.precise)
    cap = np.float32(config.cap)
    if config.combine == "dist_conf":
        lo, hi, _, _ = cv2.minMaxLoc(u)
        conf = (np.float32(hi) - u) * np.float32(1.0 / (hi - lo))     # 1 − û; hi > lo here
        cost += np.float32(config.conf_offset)
        cost *= conf
        np.minimum(cost, cap, out=cost)
    elif config.combine == "dist_plus_prob":
        pmax = cv2.max(cv2.max(planes[0], planes[1]), planes[2])
        k = 1.0 / NUM_CLASSES
        g = np.clip((pmax - np.float32(k)) * np.float32(1.0 / (1.0 - k)), 0.0, 1.0)
        cost += np.float32(config.prob_weight * config.cap) * g
        np.minimum(cost, cap, out=cost)
    return _finish(cost, border, width, height, unit, config, "d+", config.combine)


def costmap_d(perception: PerceptionOutput, config: CostMapConfig = CostMapConfig()) -> CostMap:
    """Baseline "D" (Pauls et al.): capped distance to the arg-max class borders.

    ``combine`` and ``lane_prob_min`` do not apply; scale, cap, blur and padding as for D+.

    Args:
        perception: probs (3,H,W), finite.
    Raises:
        ValueError: non-finite probabilities.
    """
    width, height = perception.size
    size = _grid_shape(width, height, config.scale)
    unit = 2.0 / (size[0] / width + size[1] / height)
    if size == (width, height):
        _check_finite("probs", perception.probs)
        probs = perception.probs
    else:
        probs = np.stack([_resize(p, size) for p in perception.probs])
        _check_finite("probs", probs)
    border = label_borders(argmax_labels(probs))
    if cv2.countNonZero(border) == 0:
        return _constant(width, height, size, unit, config, "d", "")
    cost = _distance(border, unit, config.cap, config.precise)
    return _finish(cost, border, width, height, unit, config, "d", "")


def build_costmap(perception: PerceptionOutput, kind: str,
                  config: CostMapConfig = CostMapConfig()) -> CostMap:
    """Cost map of ``kind`` "d+" (:func:`costmap_dplus`) or "d" (:func:`costmap_d`)."""
    key = kind.lower() if isinstance(kind, str) else kind
    if key == "d+":
        return costmap_dplus(perception, config)
    if key == "d":
        return costmap_d(perception, config)
    raise ValueError(f"cost map: unknown kind {kind!r}, expected one of {', '.join(KINDS)}")


def costmap_from_array(cost: np.ndarray, cap: float, outside_ramp: float = 12.0,
                       border: np.ndarray | None = None) -> CostMap:
    """Wrap a full-resolution cost image (no blur) as a :class:`CostMap` (tests, synthetic maps).

    Args:
        cost: (H,W) finite cost in pixels.
        cap: value off the image.
        outside_ramp: off-image ramp to ``cap`` (pixels).
        border: optional (H,W) bool border image.
    """
    c = np.asarray(cost, dtype=np.float32)
    if c.ndim != 2 or not np.isfinite(c).all():
        raise ValueError(f"cost map: cost must be a finite (H,W) array, got shape {c.shape}")
    h, w = c.shape
    grid, pad = pad_to_constant(c, outside_ramp, cap)
    b = np.zeros((h, w), bool) if border is None else np.asarray(border, dtype=bool)
    return CostMap(grid, pad, w, h, float(cap), b)
