"""Summary of a map, as printed by ``sparseloc map-info``."""

from __future__ import annotations

from .model import HdMap


def map_summary(hd: HdMap) -> dict:
    """Counts and extent of a map.

    Keys: ``lanelets``, ``road_lanelets``, ``lanelets_missing_bounds``, ``lane_border_km`` (visible lane-border length in km
    by kind), ``lane_border_km_total``, ``traffic_lights``, ``extent_m`` (``min``, ``max`` and
    ``size`` as [x, y, z] in metres, local frame), ``origin`` (lat, lon, alt).
    """
    lo, hi = hd.extent()
    by_kind = {k: v / 1000.0 for k, v in hd.lane_border_length_by_kind().items()}
    return {
        "lanelets": len(hd.lanelets),
        "road_lanelets": len(hd.road_lanelets),
        "lane_border_km": {k: round(v, 4) for k, v in by_kind.items()},
        "lane_border_km_total": round(sum(by_kind.values()), 4),
        "traffic_lights": len(hd.traffic_lights),
        "lanelets_missing_bounds": len(hd.lanelets_missing_bounds),
        "extent_m": {"min": [round(float(v), 3) for v in lo],
                     "max": [round(float(v), 3) for v in hi],
                     "size": [round(float(v), 3) for v in hi - lo]},
        "origin": {"lat": hd.origin.lat, "lon": hd.origin.lon, "alt": hd.origin.alt},
    }


FORMAT_NAMES = {"lanelet2": "Lanelet2 (OSM)", "lyft": "Lyft Level 5 semantic map (protobuf)",
                "av2": "Argoverse 2 vector map (JSON)"}


def format_summary(name: str, s: dict, fmt: str | None = None) -> str:
    """The summary as lines for a person (``fmt``: the file's format, one of
    :data:`sparseloc.maps.FORMATS`, printed when given)."""
    size = s["extent_m"]["size"]
    out = [
        f"map            {name}",
        *([f"format         {FORMAT_NAMES.get(fmt, fmt)}"] if fmt else []),
        f"origin         lat {s['origin']['lat']:.7f}  lon {s['origin']['lon']:.7f}  alt {s['origin']['alt']:.2f} m",
        f"lanelets       {s['lanelets']}  (road: {s['road_lanelets']})",
        f"traffic lights {s['traffic_lights']}",
        f"lane borders   {s['lane_border_km_total']:.3f} km visible",
    ]
    for kind, km in s["lane_border_km"].items():
        out.append(f"  {kind:<12} {km:8.3f} km")
    out.append(f"extent         {size[0]:.1f} m x {size[1]:.1f} m, height range {size[2]:.1f} m")
    if s.get("lanelets_missing_bounds"):
        out.append(f"warning        {s['lanelets_missing_bounds']} lanelets have a missing bound")
    return "\n".join(out)
