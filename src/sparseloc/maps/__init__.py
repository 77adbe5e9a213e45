"""Sparse HD maps: the model, its readers (Lanelet2, Lyft Level 5 semantic map, Argoverse 2) and
Lanelet2 writer, and the spatial index used every frame."""

from .frame import MapFrame, choose_map_frame, geo_origin
from .index import MapIndex, VisibleMap, resample_polyline
from .info import format_summary, map_summary
from .av2_io import read_av2_map
from .io import FORMATS, map_format, read_map
from .lanelet2_io import read_lanelet2, to_lanelet2_map, write_lanelet2
from .lyft_io import read_lyft_semantic_map
from .model import (
    ROAD_SUBTYPES,
    VISIBLE_BORDER_TYPES,
    GeoOrigin,
    HdMap,
    Lanelet,
    LineString,
    TrafficLight,
    TrafficLightRule,
    border_kind,
)

__all__ = [
    "MapFrame", "choose_map_frame", "geo_origin", "read_map", "MapIndex", "VisibleMap", "resample_polyline", "format_summary", "map_summary",
    "read_lanelet2", "read_lyft_semantic_map", "read_av2_map", "FORMATS", "map_format", "to_lanelet2_map", "write_lanelet2", "ROAD_SUBTYPES", "VISIBLE_BORDER_TYPES", "GeoOrigin",
    "HdMap", "Lanelet", "LineString", "TrafficLight", "TrafficLightRule", "border_kind",
]
