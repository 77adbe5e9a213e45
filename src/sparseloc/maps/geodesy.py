"""WGS84 geodesy for map readers: geodetic ↔ ECEF, and local ENU frames as rigid transforms.

A local ENU frame about a :class:`GeoOrigin` is ``T_ecef_enu``: its origin at the geodetic point,
x east, y north, z up (the frame ``lanelet2``'s ``LocalCartesianProjector`` and l5kit's
``pymap3d.enu2ecef`` use). Moving points between two such frames is one rigid transform
``T_enu2_enu1 = inv(T_ecef_enu2) @ T_ecef_enu1`` (exact, no projection involved).
"""

from __future__ import annotations

import numpy as np

from .model import GeoOrigin

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


def geodetic_to_ecef(lat_deg, lon_deg, h) -> np.ndarray:
    """ECEF position(s) (...,3) in metres of latitude/longitude (degrees) and ellipsoidal height (m)."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    h = np.asarray(h, dtype=float)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    return np.stack([(n + h) * np.cos(lat) * np.cos(lon),
                     (n + h) * np.cos(lat) * np.sin(lon),
                     (n * (1.0 - WGS84_E2) + h) * np.sin(lat)], axis=-1)


def ecef_to_geodetic(P) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Latitude, longitude (degrees) and ellipsoidal height (m) of ECEF points (...,3).

    Fixed-point iteration on the latitude (converges to < 1e-12 rad in a few steps near the
    Earth's surface)."""
    P = np.asarray(P, dtype=float)
    x, y, z = P[..., 0], P[..., 1], P[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - WGS84_E2))
    for _ in range(8):
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
        h = p / np.maximum(np.cos(lat), 1e-12) - n
        lat = np.arctan2(z, p * (1.0 - WGS84_E2 * n / (n + h)))
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    h = p / np.maximum(np.cos(lat), 1e-12) - n
    return np.degrees(lat), np.degrees(lon), h


def T_ecef_enu(origin: GeoOrigin) -> np.ndarray:
    """(4,4) pose of the ENU frame about ``origin`` in ECEF (columns: east, north, up, origin)."""
    lat, lon = np.radians(origin.lat), np.radians(origin.lon)
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    T = np.eye(4)
    T[:3, 0] = [-so, co, 0.0]
    T[:3, 1] = [-sl * co, -sl * so, cl]
    T[:3, 2] = [cl * co, cl * so, sl]
    T[:3, 3] = geodetic_to_ecef(origin.lat, origin.lon, origin.alt)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse (4,4) of a rigid transform."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def transform(T: np.ndarray, P) -> np.ndarray:
    """Points (N,3) mapped by the (4,4) transform ``T``."""
    P = np.asarray(P, dtype=float).reshape(-1, 3)
    return P @ T[:3, :3].T + T[:3, 3]


def origin_of(T_ecef_frame: np.ndarray) -> GeoOrigin:
    """The geodetic position of a frame's origin given as its (4,4) pose in ECEF."""
    lat, lon, h = ecef_to_geodetic(np.asarray(T_ecef_frame, dtype=float)[:3, 3])
    return GeoOrigin(float(lat), float(lon), float(h))


def geodetic_centre(P_ecef) -> GeoOrigin:
    """Centre of the latitude/longitude extent of ECEF points (N,3), at their lowest height."""
    lat, lon, h = ecef_to_geodetic(np.asarray(P_ecef, dtype=float).reshape(-1, 3))
    return GeoOrigin(float(0.5 * (lat.min() + lat.max())), float(0.5 * (lon.min() + lon.max())),
                     float(h.min()))
