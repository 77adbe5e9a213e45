"""Sparse HD maps: the model, Lanelet2 IO, and the spatial index used every frame."""

from .frame import MapFrame, choose_map_frame, geo_origin
from .index import MapIndex, VisibleMap, resample_polyline
from .info import format_summary, map_summary
from .lanelet2_io import read_lanelet2, read_map, to_lanelet2_map, write_lanelet2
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
    "read_lanelet2", "to_lanelet2_map", "write_lanelet2", "ROAD_SUBTYPES", "VISIBLE_BORDER_TYPES", "GeoOrigin",
    "HdMap", "Lanelet", "LineString", "TrafficLight", "TrafficLightRule", "border_kind",
]
