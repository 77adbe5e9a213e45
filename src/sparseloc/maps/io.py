"""One entry point for every map format: :func:`read_map` picks the reader by content or name.

=========  ==========================================  =====================================
format     file                                        reader
=========  ==========================================  =====================================
lanelet2   ``*.osm`` (OSM XML)                          :mod:`sparseloc.maps.lanelet2_io`
lyft       ``semantic_map.pb`` (l5kit MapFragment)      :mod:`sparseloc.maps.lyft_io`
av2        ``log_map_archive_*.json`` (Argoverse 2)     :mod:`sparseloc.maps.av2_io`
=========  ==========================================  =====================================

Every reader takes the same arguments and applies the same frame rule
(:func:`~sparseloc.maps.frame.choose_map_frame`) and errors (:class:`~sparseloc.errors.MapError`).
"""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import MapError
from .frame import MapFrame
from .model import GeoOrigin, HdMap

FORMATS = ("lanelet2", "lyft", "av2")
_BY_SUFFIX = {".osm": "lanelet2", ".xml": "lanelet2", ".pb": "lyft", ".bin": "lyft", ".json": "av2"}


def map_format(path: str | os.PathLike) -> str:
    """The format of a map file (one of :data:`FORMATS`): XML content (``<``) is Lanelet2 and
    JSON content (``{``) Argoverse 2; other content goes by the extension (``.osm``, ``.pb``,
    ``.json``), and a file of other bytes is taken for a protobuf (Lyft).

    Raises:
        MapError: the path is a directory.
    """
    path = Path(path)
    if path.is_dir():
        raise MapError(path, "is a directory, not a map file (a Lanelet2 .osm, a Lyft semantic_map.pb "
                             "or an Argoverse 2 log_map_archive_*.json)")
    head = b""
    try:
        with open(path, "rb") as f:
            head = f.read(256).lstrip(b"\xef\xbb\xbf \t\r\n")
    except OSError:
        pass
    if head.startswith(b"<"):
        return "lanelet2"
    if head.startswith((b"{", b"[")):
        return "av2"
    by_name = _BY_SUFFIX.get(path.suffix.lower())
    if by_name is not None:
        return by_name
    return "lyft" if head else "lanelet2"


def read_map(path: str | os.PathLike, origin: GeoOrigin | None = None,
             sequence_origin: GeoOrigin | None = None, *, require_road: bool = True,
             note=None, format: str | None = None) -> tuple[HdMap, MapFrame]:
    """Load a map of any of :data:`FORMATS` in the frame chosen by
    :func:`~sparseloc.maps.frame.choose_map_frame`.

    Args:
        path: the map file.
        origin: the user's origin (``--origin``); wins over everything.
        sequence_origin: the drive's own ``map_origin`` (used when ``origin`` is None).
        require_road: raise when the map has no road lanelet (a localization map needs one).
        note: called with a line for the user when the frame fell back to the map's extent.
        format: one of :data:`FORMATS`; default :func:`map_format`.
    Returns:
        the map and its :class:`MapFrame`.
    Raises:
        MapError: one line naming the file and what is wrong with it.
    """
    fmt = format or map_format(path)
    if fmt == "lanelet2":
        from .lanelet2_io import read_map as read
    elif fmt == "lyft":
        from .lyft_io import read_lyft_frame as read
    elif fmt == "av2":
        from .av2_io import read_av2_frame as read
    else:
        raise ValueError(f"unknown map format {fmt!r} (one of {', '.join(FORMATS)})")
    return read(path, origin, sequence_origin, require_road=require_road, note=note)
