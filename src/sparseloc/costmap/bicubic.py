"""Bicubic (Keys) sampling with analytic gradient, and the padding that makes it safe off-image.

Keys cubic convolution with a = -0.5 (the Catmull-Rom spline): it interpolates (weights (0, 1, 0,
0) at integer positions), reproduces quadratics and is C1, so the sampled cost has a continuous
gradient. Grid coordinates: sample (x, y) of ``grid[y, x]`` at integer positions, x along columns.
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

#: Keys (a = -0.5) weights as polynomials in the fraction f: w_tap = Σ_k f^k · _KEYS[k, tap] for
#: the taps floor(x) + (-1, 0, 1, 2).
_KEYS = 0.5 * np.array([[0.0, 2.0, 0.0, 0.0],
                        [-1.0, 0.0, 1.0, 0.0],
                        [2.0, -5.0, 4.0, -1.0],
                        [-1.0, 3.0, -3.0, 1.0]])
_DPOW = np.array([[1.0], [2.0], [3.0]])   # d f^k / d f = k f^(k-1): rows k = 1, 2, 3


def keys_weights(f: np.ndarray, taps_first: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Keys (a = -0.5) weights and their derivatives for the taps floor(x) + (-1, 0, 1, 2).

    Args:
        f: (...,) fractional part x - floor(x) in [0, 1).
        taps_first: return (4,...) arrays instead (the tap index first).
    Returns:
        w: (...,4) weights (sum to 1), dw: (...,4) d w / d x (sum to 0).
    """
    f = np.asarray(f, dtype=float)
    powers = np.empty((4,) + f.shape)
    powers[0] = 1.0
    powers[1] = f
    np.multiply(f, f, out=powers[2])
    np.multiply(powers[2], f, out=powers[3])
    flat = powers.reshape(4, -1)
    w = (_KEYS.T @ flat).reshape(powers.shape)
    dw = ((_KEYS[1:] * _DPOW).T @ flat[:3]).reshape(powers.shape)
    if taps_first:
        return w, dw
    return np.moveaxis(w, 0, -1), np.moveaxis(dw, 0, -1)


def sample_bicubic(grid: np.ndarray, x: np.ndarray, y: np.ndarray,
                   fill: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bicubic value and gradient of ``grid`` at (x, y), vectorised.

    Points whose 4×4 neighbourhood is not fully inside the grid (x outside ``[1, W-3]`` or y
    outside ``[1, H-3]``), and non-finite points, get ``fill`` with zero gradient; pad the grid so
    that its outer 4 pixels equal ``fill`` and this is continuous (:func:`pad_to_constant`).

    Args:
        grid: (H,W) float image, H, W >= 4.
        x, y: (N,) grid coordinates (x along columns, y along rows).
        fill: value outside.
    Returns:
        value (N,), d value / dx (N,), d value / dy (N,), float64.
    """
    x = np.asarray(x, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float).reshape(-1)
    h, w = grid.shape
    fill = float(fill)
    with np.errstate(invalid="ignore"):
        inside = (x >= 1.0) & (x <= w - 3.0) & (y >= 1.0) & (y <= h - 3.0)   # NaN -> False
    n = int(np.count_nonzero(inside))
    if n == len(x):
        xs, ys = x, y
    elif n == 0:
        return np.full(x.shape, fill), np.zeros(x.shape), np.zeros(x.shape)
    else:
        xs, ys = x[inside], y[inside]
    ix, iy = np.floor(xs), np.floor(ys)
    # weights of both axes at once: rows are the taps -1 … 2, columns x then y
    wts, dwts = keys_weights(np.concatenate([xs - ix, ys - iy]), taps_first=True)   # (4,2n)
    wx, wy, dwx, dwy = wts[:, :n], wts[:, n:], dwts[:, :n], dwts[:, n:]
    taps = (np.arange(-1, 3)[:, None] * w + np.arange(-1, 3)[None, :]).reshape(4, 4, 1)
    base = iy.astype(np.intp) * w + ix.astype(np.intp)
    # relative to fill: a neighbourhood that is all fill gives exactly fill and zero gradient
    patch = np.ascontiguousarray(grid).ravel().take(taps + base).astype(float) - fill   # (4 rows, 4 cols, n)
    along_x = (patch * wx).sum(axis=1)                                     # (4 rows, n)
    d_along_x = (patch * dwx).sum(axis=1)
    v = fill + (wy * along_x).sum(axis=0)
    vx = (wy * d_along_x).sum(axis=0)
    vy = (dwy * along_x).sum(axis=0)
    if n == len(x):
        return v, vx, vy
    value = np.full(x.shape, fill)
    gx = np.zeros(x.shape)
    gy = np.zeros(x.shape)
    value[inside], gx[inside], gy[inside] = v, vx, vy
    return value, gx, gy


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def pad_width(ramp: float) -> int:
    """Pixels of padding for a ramp of ``ramp`` grid pixels: the ramp plus 4 constant pixels."""
    return int(math.ceil(max(ramp, 0.0))) + 4


def pad_to_constant(img: np.ndarray, ramp: float, value: float) -> tuple[np.ndarray, int]:
    """Pad ``img`` so that it rises continuously to ``value`` outside.

    Each padded pixel blends the replicated edge pixel e with ``value``:
    ``e·(1 − s) + value·s``, s = smoothstep(d / ramp), d = Chebyshev distance (pixels) outside the
    image. s reaches 1 at d = ramp, and the outermost 4 (or more) pixels equal ``value`` exactly,
    so :func:`sample_bicubic` with ``fill=value`` is continuous, with a continuous gradient,
    across the image edge and across the end of the padding.

    Args:
        img: (H,W) float32.
        ramp: length of the ramp in pixels (> 0; 0 jumps to ``value`` right outside the image).
        value: the constant outside.
    Returns:
        padded (H+2P, W+2P) float32, P = :func:`pad_width` (ramp).
    """
    h, w = img.shape
    p = pad_width(ramp)
    out = cv2.copyMakeBorder(np.ascontiguousarray(img, dtype=np.float32), p, p, p, p,
                             cv2.BORDER_REPLICATE)
    top, bottom, left, right = _ramp_weights(h, w, p, max(float(ramp), 1e-9), float(value))
    for region, (keep, add) in ((out[:p], top), (out[p + h:], bottom), (out[p:p + h, :p], left),
                                (out[p:p + h, p + w:], right)):
        region *= keep
        region += add
    return out, p


@functools.lru_cache(maxsize=32)
def _ramp_weights(h: int, w: int, p: int, ramp: float, value: float):
    """The padding's blend weights of an (h,w) image, per region (top, bottom, left, right):
    (1 − s, value·s) float32, read-only (the same every frame of a camera, so kept)."""
    # smoothstep is monotone, so s(max(dx, dy)) = max(s(dx), s(dy)): two 1-D weight vectors
    sx = _smoothstep(_outside(w, p) / ramp).astype(np.float32)      # (W+2P,)
    sy = _smoothstep(_outside(h, p) / ramp).astype(np.float32)      # (H+2P,)
    c = np.float32(value)
    out = []
    for s in (np.maximum(sy[:p, None], sx[None, :]), np.maximum(sy[p + h:, None], sx[None, :]),
              sx[None, :p], sx[None, p + w:]):
        keep, add = 1.0 - s, c * s
        keep.flags.writeable = add.flags.writeable = False
        out.append((keep, add))
    return tuple(out)


def _outside(n: int, p: int) -> np.ndarray:
    """(n+2p,) distance of each padded index from the unpadded range [p, p+n-1]."""
    idx = np.arange(n + 2 * p)
    return np.maximum(np.maximum(p - idx, idx - (p + n - 1)), 0).astype(float)
