"""How a frame looks: light colour, sun, haze, sky, exposure (:class:`Appearance`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..ground import DEFAULT_SUN_AZIMUTH, DEFAULT_SUN_ELEVATION, sun_vector


def kelvin_rgb(kelvin: float) -> np.ndarray:
    """(3,) RGB in 0..1 of a black body at ``kelvin`` (Tanner Helland's fit, 1000–40000 K)."""
    t = float(np.clip(kelvin, 1000.0, 40000.0)) / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = (99.4708025861 * np.log(t) - 161.1195681661 if t <= 66
         else 288.1221695283 * (t - 60) ** -0.0755148492)
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * np.log(t - 10) - 305.0447927307)
    return np.clip(np.array([r, g, b]), 1.0, 255.0) / 255.0


@dataclass(frozen=True)
class Appearance:
    """How one frame looks: light, atmosphere and camera.

    Attributes:
        sun_elevation, sun_azimuth: direction toward the sun (rad; azimuth from world x toward y).
            It shades faces; ground shadows stay those baked for the world's default sun.
        exposure: overall gain.
        color_temperature: of the light (K). White balance is set for 6500 K and corrects half of
            any difference: dusk stays warm, overcast slightly blue.
        sky_zenith, sky_horizon: RGB (0..255) of the sky overhead and at the horizon (= haze colour).
        haze: extinction (1/m): a point d metres away keeps exp(-haze · d) of its own colour.
        shadow_strength: share of direct sunlight, 0 (overcast, no shadows) … 1 (hard shadows).
        motion_blur_px: length of a linear blur (px); ``motion_blur_angle`` its direction
            (rad, 0 = along u).
        noise_sigma: Gaussian sensor noise (0..255 units).
        jpeg_quality: quality for :func:`encode_jpeg` (the renderer itself does not compress).
        name: ``day``, ``dusk``, ``overcast`` or any label.

    The fields below are the harder worlds of :mod:`sparseloc.sim.conditions` (night, rain, low
    sun); at their defaults the renderer draws exactly what it drew before they existed.

    Attributes:
        light_level: share of the daylight (sun and sky) on every surface that does not glow
            itself (1 = day; night ≈ 0.05). Lit traffic lamps, car lamps and lit windows keep
            their own brightness.
        headlights: strength of the ego car's low beams (0 = off): two cones from the front of
            the car, cut off just below the horizontal, lighting road and objects ahead.
        bloom: halo of bright pixels (0 = none): light scattered in the lens around lamps.
        wet: wet road (0 = dry … 1 = soaked): darker asphalt that mirrors what is above it
            (Fresnel: strongest far away, at grazing angles), in puddles.
        rain: falling rain (0 = none … 1 = heavy): streaks, lower contrast.
        glare: veiling glare toward the sun (0 = none … 1 = strong): light scattered in the lens
            and windscreen when the camera looks near the sun.
    """

    sun_elevation: float = float(DEFAULT_SUN_ELEVATION)
    sun_azimuth: float = float(DEFAULT_SUN_AZIMUTH)
    exposure: float = 1.0
    color_temperature: float = 6500.0
    sky_zenith: tuple[float, float, float] = (92.0, 142.0, 212.0)
    sky_horizon: tuple[float, float, float] = (196.0, 210.0, 226.0)
    haze: float = 0.003
    shadow_strength: float = 0.65
    motion_blur_px: float = 0.0
    motion_blur_angle: float = 0.0
    noise_sigma: float = 2.0
    jpeg_quality: int = 90
    name: str = "day"
    light_level: float = 1.0
    headlights: float = 0.0
    bloom: float = 0.0
    wet: float = 0.0
    rain: float = 0.0
    glare: float = 0.0

    @property
    def conditioned(self) -> bool:
        """Whether any of the harder-world effects is on (else the frame is drawn as before)."""
        return (self.light_level != 1.0 or self.headlights > 0 or self.bloom > 0 or self.wet > 0
                or self.rain > 0 or self.glare > 0)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.light_level) and 0.0 < self.light_level <= 1.0):
            raise ValueError(f"appearance: light_level must be in (0, 1], got {self.light_level}")
        for name in ("headlights", "bloom", "wet", "rain", "glare"):
            v = getattr(self, name)
            if not (np.isfinite(v) and 0.0 <= v <= 2.0):
                raise ValueError(f"appearance: {name} must be in [0, 2], got {v}")
        for name in ("sun_elevation", "sun_azimuth", "exposure", "color_temperature", "haze",
                     "shadow_strength", "motion_blur_px", "motion_blur_angle", "noise_sigma"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"appearance: {name} must be finite, got {getattr(self, name)}")
        if not 0.0 <= self.shadow_strength <= 1.0:
            raise ValueError(f"appearance: shadow_strength must be in [0, 1], got {self.shadow_strength}")
        if self.exposure <= 0 or self.haze < 0 or self.noise_sigma < 0 or self.motion_blur_px < 0:
            raise ValueError("appearance: exposure must be positive; haze, noise_sigma and "
                             "motion_blur_px must not be negative")
        if not 1 <= int(self.jpeg_quality) <= 100:
            raise ValueError(f"appearance: jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        for name in ("sky_zenith", "sky_horizon"):
            c = np.asarray(getattr(self, name), dtype=float)
            if c.shape != (3,) or not np.all(np.isfinite(c)):
                raise ValueError(f"appearance: {name} must be an RGB triple, got {getattr(self, name)}")

    @property
    def sun(self) -> np.ndarray:
        """(3,) unit vector toward the sun."""
        return sun_vector(self.sun_elevation, self.sun_azimuth)

    def white_balance(self) -> np.ndarray:
        """(3,) RGB gains of the light's colour after the camera's partial white balance."""
        g = kelvin_rgb(self.color_temperature) / kelvin_rgb(6500.0)
        g = np.sqrt(g)
        return g / g.mean()

    @classmethod
    def random(cls, rng: np.random.Generator) -> "Appearance":
        """A random look: sunny day (55 %), dusk (20 %) or overcast (25 %)."""
        kind = rng.choice(["day", "dusk", "overcast"], p=[0.55, 0.2, 0.25])
        blur = float(rng.uniform(0.5, 5.0)) if rng.random() < 0.3 else 0.0
        common = dict(sun_azimuth=float(rng.uniform(0, 2 * np.pi)), motion_blur_px=blur,
                      motion_blur_angle=float(rng.normal(0.0, 0.4)),
                      jpeg_quality=int(rng.integers(70, 96)), name=str(kind))
        if kind == "day":
            zen = np.array([rng.uniform(70, 110), rng.uniform(120, 155), rng.uniform(195, 235)])
            return cls(sun_elevation=float(np.radians(rng.uniform(25, 70))),
                       exposure=float(rng.uniform(0.88, 1.15)),
                       color_temperature=float(rng.uniform(5200, 7000)),
                       sky_zenith=tuple(zen), sky_horizon=tuple(np.minimum(zen + [105, 65, 15], 245)),
                       haze=float(rng.uniform(0.001, 0.005)),
                       shadow_strength=float(rng.uniform(0.5, 0.85)),
                       noise_sigma=float(rng.uniform(1.0, 4.0)), **common)
        if kind == "dusk":
            return cls(sun_elevation=float(np.radians(rng.uniform(2, 12))),
                       exposure=float(rng.uniform(0.6, 0.85)),
                       color_temperature=float(rng.uniform(2800, 4200)),
                       sky_zenith=(rng.uniform(50, 80), rng.uniform(65, 95), rng.uniform(120, 160)),
                       sky_horizon=(rng.uniform(215, 245), rng.uniform(140, 175), rng.uniform(90, 130)),
                       haze=float(rng.uniform(0.003, 0.009)),
                       shadow_strength=float(rng.uniform(0.3, 0.6)),
                       noise_sigma=float(rng.uniform(3.0, 7.0)), **common)
        grey = rng.uniform(165, 205)
        return cls(sun_elevation=float(np.radians(rng.uniform(30, 60))),
                   exposure=float(rng.uniform(0.85, 1.05)),
                   color_temperature=float(rng.uniform(6500, 8500)),
                   sky_zenith=(grey - 12, grey - 6, grey + 4), sky_horizon=(grey + 15, grey + 18, grey + 22),
                   haze=float(rng.uniform(0.004, 0.012)),
                   shadow_strength=float(rng.uniform(0.0, 0.15)),
                   noise_sigma=float(rng.uniform(2.0, 5.0)), **common)


def frame_lighting(app: Appearance) -> tuple[np.ndarray, float, float, float]:
    """Sun (3,), and the lighting model ``L(n) = (amb + dir · max(0, n·sun)) / norm``."""
    k = float(app.shadow_strength)
    amb = (1.0 - k) + 0.35 * k
    direct = 1.3 * k
    norm = amb + direct * 0.8
    return app.sun, amb, direct, norm
