"""The harder worlds' light and weather, as pure functions on a frame (night, rain, low sun).

Used by :meth:`~sparseloc.sim.render.renderer.Renderer.render` only when the frame's
:class:`~sparseloc.sim.render.appearance.Appearance` asks for them (``Appearance.conditioned``),
so that a frame of a clean world is drawn byte for byte as before. Images are (H,W,3) float32
in 0..255 (before clipping); pixel arrays (N,) are the frame's pixels in row-major order.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..ground import periodic_noise

# The ego car's low beams, in the vehicle frame (x forward from the rear axle, y left, z up).
HEADLAMPS = np.array([[3.6, 0.72, 0.65], [3.6, -0.72, 0.65]])
BEAM_HALF_WIDTH = 0.38     # rad: horizontal standard deviation of each beam
BEAM_CUTOFF = 0.004        # rad: the cut-off lies this far above the horizontal through the lamp
BEAM_GAIN = 45.0           # illuminance (in units of daylight) × m² at the beam's centre
PUDDLE_TEXEL = 0.5         # m: texel of the puddle pattern on the ground
PUDDLE_SIZE = 256          # texels: its period (128 m)


def headlight_illuminance(points_vehicle: np.ndarray, strength: float) -> np.ndarray:
    """(N,) float32 illuminance of the low beams, in units of daylight, at points (N,3) in the
    vehicle frame (``strength`` 1 = a normal car's): each beam falls off as a Gaussian in
    azimuth, is cut off just above the horizontal, is strongest just below it (it is aimed at
    far road) and falls with the squared distance; at most 1.5."""
    P = np.asarray(points_vehicle, dtype=np.float32)
    E = np.zeros(len(P), np.float32)
    for lamp in HEADLAMPS.astype(np.float32):
        v = P - lamp
        dh = np.hypot(v[:, 0], v[:, 1])
        down = np.arctan2(-v[:, 2], np.maximum(dh, np.float32(1e-3)))
        az = np.arctan2(v[:, 1], v[:, 0])
        beam = np.exp(np.float32(-0.5) * (az / np.float32(BEAM_HALF_WIDTH)) ** 2) * (v[:, 0] > 0)
        beam *= np.clip((down + np.float32(BEAM_CUTOFF)) / np.float32(0.012), 0.0, 1.0)
        beam *= np.exp(-np.maximum(down, 0.0) / np.float32(0.12))
        E += beam / (dh * dh + v[:, 2] * v[:, 2] + np.float32(1.0))
    return np.minimum(E * np.float32(BEAM_GAIN * strength), np.float32(1.5))


def mirror_rows(elevation: np.ndarray) -> np.ndarray:
    """(H,) float32 row of the mirror image of each row about the horizon, for a level road.

    Args:
        elevation: (H,) sine of the elevation of each row's ray (a column near the image
            centre), decreasing downward.
    Returns:
        for each row, the (fractional) row whose elevation is the negative of its own; rows
        mirrored above the image get row 0.
    """
    e = np.asarray(elevation, dtype=np.float64)
    rows = np.arange(len(e), dtype=np.float64)
    return np.interp(-e, e[::-1], rows[::-1]).astype(np.float32)


def puddle_texture(seed: int) -> np.ndarray:
    """(PUDDLE_SIZE, PUDDLE_SIZE) float32 in 0..1: where water stands (1) on a wet road (seeded)."""
    n = periodic_noise(np.random.default_rng([seed, 0x70756464]), PUDDLE_SIZE, 3.0)
    return np.clip(0.45 + 0.6 * n, 0.0, 1.0).astype(np.float32)


def wet_road(img: np.ndarray, elevation: np.ndarray, road: np.ndarray, ground: np.ndarray,
             puddles: np.ndarray, wet: float) -> np.ndarray:
    """A wet road: darker ground that mirrors the scene above it (Fresnel-weighted, smeared
    vertically as on real wet asphalt, strongest in puddles).

    Args:
        img: (H,W,3) float32 frame.
        elevation: (H,W) float32 sine of each pixel's ray elevation.
        road, ground: (H,W) bool road pixels and any ground pixels.
        puddles: (H,W) float32 0..1 standing water at each ground pixel.
        wet: 0..1.
    Returns:
        (H,W,3) float32.
    """
    H, W = road.shape
    rows = mirror_rows(elevation[:, W // 2])
    map_y = np.repeat(rows[:, None], W, axis=1)
    map_x = np.repeat(np.arange(W, dtype=np.float32)[None], H, axis=0)
    refl = cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    refl = cv2.GaussianBlur(refl, (3, 31), sigmaX=1.0, sigmaY=7.0)
    cos_i = np.clip(-elevation, 0.0, 1.0)
    fresnel = np.float32(0.02) + np.float32(0.98) * (np.float32(1.0) - cos_i) ** 5
    share = np.where(road, np.float32(1.0), np.where(ground, np.float32(0.35), np.float32(0.0)))
    w = np.clip(np.float32(wet) * share * fresnel * (np.float32(0.35) + np.float32(0.65) * puddles),
                0.0, 0.9)[..., None]
    dark = np.float32(1.0) - np.float32(0.4 * wet) * share[..., None]
    return img * dark * (np.float32(1.0) - w) + refl * w


def sun_glare(img: np.ndarray, cos_to_sun: np.ndarray, glare: float, visible: float,
              sun_px: np.ndarray | None, gains: np.ndarray) -> np.ndarray:
    """Veiling glare toward a low sun, and ghost images of it along the line through the centre.

    Args:
        img: (H,W,3) float32.
        cos_to_sun: (H,W) float32 cosine of the angle between each pixel's ray and the sun.
        glare: 0..1 strength. visible: 0..1 how much of the sun the camera sees (an occluded
            sun still scatters a little).
        sun_px: (2,) the sun's image position (may lie outside the image) or None behind.
        gains: (3,) the frame's exposure × white balance.
    """
    H, W = cos_to_sun.shape
    k = np.float32(glare * (0.25 + 0.75 * visible))
    veil = k * (np.float32(0.22) * np.exp((cos_to_sun - 1.0) * np.float32(5.0))
                + np.float32(0.55) * np.exp((cos_to_sun - 1.0) * np.float32(90.0)))
    tint = np.array([255.0, 232.0, 190.0], np.float32) * gains.astype(np.float32)
    out = img * (np.float32(1.0) - np.float32(0.5) * veil[..., None]) + veil[..., None] * tint
    if sun_px is not None and visible > 0 and np.all(np.abs(sun_px - [W / 2, H / 2]) < [1.5 * W, 1.5 * H]):
        c = np.array([W / 2, H / 2])
        ghosts = np.zeros((H, W), np.float32)
        for s, r, a in ((0.45, 9, 0.5), (0.85, 22, 0.25), (1.35, 14, 0.35), (1.8, 40, 0.12)):
            p = c + (c - sun_px) * s
            cv2.circle(ghosts, (int(round(p[0])), int(round(p[1]))), r, a, -1, cv2.LINE_AA)
        ghosts = cv2.GaussianBlur(ghosts, (0, 0), 2.5)
        out += (ghosts * np.float32(glare * visible * 70.0))[..., None] * np.array([0.9, 1.0, 0.8], np.float32)
    return out


def bloom(img: np.ndarray, strength: float, threshold: float = 170.0) -> np.ndarray:
    """Light scattered around bright pixels (lamps): the part above ``threshold``, blurred at
    two widths on a quarter-size image, added back."""
    H, W = img.shape[:2]
    bright = np.maximum(img - np.float32(threshold), 0.0)
    small = cv2.resize(bright, (max(1, W // 4), max(1, H // 4)), interpolation=cv2.INTER_AREA)
    halo = 0.6 * cv2.GaussianBlur(small, (0, 0), 1.5) + 0.4 * cv2.GaussianBlur(small, (0, 0), 5.0)
    halo = cv2.resize(halo, (W, H), interpolation=cv2.INTER_LINEAR)
    return img + np.float32(3.0 * strength) * halo


def rain(img: np.ndarray, strength: float, rng: np.random.Generator) -> np.ndarray:
    """Falling rain: lower contrast (light scattered by the drops), thin bright slanted
    streaks, and a few out-of-focus drops on the windscreen (seeded by ``rng``)."""
    H, W = img.shape[:2]
    mean = img.reshape(-1, 3).mean(axis=0)
    out = img * np.float32(1.0 - 0.3 * strength) + (np.float32(0.3 * strength) * mean).astype(np.float32)
    n = int(round(350 * strength))
    streaks = np.zeros((H, W), np.float32)
    if n:
        x = rng.uniform(0, W, n)
        y = rng.uniform(0, H, n)
        length = rng.uniform(8, 28, n)
        ang = rng.normal(0.18, 0.04)
        a = rng.uniform(0.25, 0.6, n)
        for xi, yi, li, ai in zip(x, y, length, a):
            p1 = (int(xi), int(yi))
            p2 = (int(xi + li * np.sin(ang)), int(yi + li * np.cos(ang)))
            cv2.line(streaks, p1, p2, float(ai), 1, cv2.LINE_AA)
        streaks = cv2.GaussianBlur(streaks, (3, 3), 0.7)
        out = out * (np.float32(1.0) - np.float32(0.35) * streaks[..., None]) + (
            streaks[..., None] * np.float32(0.35 * 210.0))
    drops = np.zeros((H, W), np.float32)
    for _ in range(int(round(25 * strength))):
        cv2.circle(drops, (int(rng.uniform(0, W)), int(rng.uniform(0, H))), int(rng.uniform(3, 11)), 1.0, -1,
                   cv2.LINE_AA)
    if drops.any():
        drops = cv2.GaussianBlur(drops, (0, 0), 1.5)[..., None]
        blurred = cv2.GaussianBlur(out, (0, 0), 5.0)
        out = out * (np.float32(1.0) - drops) + blurred * np.float32(1.08) * drops
    return out
