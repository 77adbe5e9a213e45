"""Which geographic origin a map is read about: one rule for every command.

A map file stores latitude/longitude; the localizer works in a local metric (ENU) frame. The
drive's poses and the map must share that frame, so the origin is chosen, in this order:

1. the origin the user gives (``--origin LAT LON [ALT]``);
2. the sequence's own ``map_origin`` (a simulated drive stores it in its Lyft log record);
3. the map's own origin, when its format carries one (a Lanelet2 OSM file may hold a
   ``<geoReference>`` PROJ string with ``+lat_0`` / ``+lon_0``, as maps converted from
   OpenDRIVE do);
4. the centre of the map's latitude/longitude extent, which the caller should *say*: a drive
   whose poses were written about another origin will not overlap the map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..errors import InputError
from .model import GeoOrigin

SOURCES = ("--origin", "sequence", "map", "extent")


@dataclass(frozen=True)
class MapFrame:
    """The origin a map is read about and where it came from (one of :data:`SOURCES`)."""

    origin: GeoOrigin | None   # None: the extent centre, found when the map is read
    source: str

    def note(self, map_path) -> str | None:
        """What to tell the user about this frame: a line for the extent-centre fallback (the
        one that silently misplaces a drive written about another origin), else None."""
        if self.source != "extent" or self.origin is None:
            return None
        return (f"note: {map_path}: no --origin and no map_origin from a drive; reading the map about "
                f"the centre of its extent (lat {self.origin.lat:.7f}, lon {self.origin.lon:.7f})")


def geo_origin(values, source: str = "--origin") -> GeoOrigin:
    """A :class:`GeoOrigin` from ``(lat, lon)`` or ``(lat, lon, alt)``, checked.

    Raises:
        InputError: not 2 or 3 numbers, non-finite, or latitude/longitude out of range.
    """
    v = [float(x) for x in values]
    if len(v) not in (2, 3):
        raise InputError(source, f"expected LAT LON [ALT], got {len(v)} number(s)")
    if not all(math.isfinite(x) for x in v):
        raise InputError(source, f"not finite: {v}")
    if not (-90.0 <= v[0] <= 90.0 and -180.0 <= v[1] <= 180.0):
        raise InputError(source, f"latitude must be in [-90, 90] and longitude in [-180, 180], got {v[0]}, {v[1]}")
    if len(v) == 3 and abs(v[2]) > 1e4:
        raise InputError(source, f"altitude {v[2]} m is not on Earth's surface")
    return GeoOrigin(*v)


def choose_map_frame(given: GeoOrigin | None = None, sequence: GeoOrigin | None = None,
                     own: GeoOrigin | None = None) -> MapFrame:
    """The frame rule above: the first of ``given``, ``sequence``, ``own`` that is set, else the
    extent centre (``origin=None``)."""
    for origin, source in ((given, "--origin"), (sequence, "sequence"), (own, "map")):
        if origin is not None:
            return MapFrame(origin, source)
    return MapFrame(None, "extent")
