"""Write simulated perception samples in the BDD100K layout (see :mod:`sparseloc.datasets.bdd100k`).

Images and drivable masks are written as they are added; ``labels/det_20/det_{split}.json`` is
written last by :meth:`Bdd100kWriter.close` (a temporary file renamed), so that an interrupted run
leaves no labels file.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np

from ..datasets.bdd100k import (
    DEFAULT_ATTRIBUTES,
    DET_TIMESTAMP,
    DRIVABLE_BACKGROUND,
    FRAME_ATTRIBUTES,
    LIGHT_COLORS,
    TRAFFIC_LIGHT,
    drivable_dir,
    image_dir,
    jpeg_size,
    labels_path,
)


def _flags(values, n: int, what: str) -> list[bool]:
    if values is None:
        return [False] * n
    a = np.asarray(values).reshape(-1)
    if len(a) != n:
        raise ValueError(f"{what} has {len(a)} values for {n} boxes")
    return [bool(v) for v in a]


def _frame_attributes(attributes: dict | None) -> dict:
    attrs = dict(DEFAULT_ATTRIBUTES)
    for k, v in (attributes or {}).items():
        if k not in FRAME_ATTRIBUTES:
            raise ValueError(f"unknown frame attribute {k!r}; BDD100K has {', '.join(FRAME_ATTRIBUTES)}")
        if v not in FRAME_ATTRIBUTES[k]:
            raise ValueError(f"{k} must be one of {', '.join(FRAME_ATTRIBUTES[k])}, got {v!r}")
        attrs[k] = v
    return {k: attrs[k] for k in ("weather", "timeofday", "scene")}


class Bdd100kWriter:
    """Writes samples (image, drivable mask, traffic-light boxes) into a BDD100K-layout folder.

    Args:
        out_dir: the dataset folder (created).
        overwrite: replace detection labels already there (removed at once); without it a folder
            holding ``labels/det_20/det_*.json`` is refused.
    """

    def __init__(self, out_dir: Path, *, overwrite: bool = False):
        self.out_dir = Path(out_dir)
        det_dir = labels_path(self.out_dir, "x").parent
        old = sorted(det_dir.glob("det_*.json")) if det_dir.is_dir() else []
        if old and not overwrite:
            raise FileExistsError(f"{self.out_dir} already holds BDD100K labels ({old[0].name}, ...); "
                                  "pass overwrite=True to replace them")
        for p in old:
            p.unlink()
        self._frames: dict[str, list[dict]] = {}
        self._next_id: dict[str, int] = {}
        self._closed = False

    def add(self, split: str, name: str, jpeg: bytes, drivable: np.ndarray, boxes: np.ndarray, *,
            occluded=None, truncated=None, colors=None, attributes: dict | None = None) -> None:
        """Write one sample's image and mask now; keep its labels for :meth:`close`.

        Args:
            split: e.g. ``train`` or ``val``.
            name: file stem (the image becomes ``<name>.jpg``).
            jpeg: the encoded image.
            drivable: (H,W) uint8 mask of the image's size, values 0 direct, 1 alternative,
                2 background.
            boxes: (N,4) traffic-light boxes [x1, y1, x2, y2] in pixels.
            occluded, truncated: (N,) bool, default all False.
            colors: N of "G", "Y", "R", "NA" (default "NA").
            attributes: frame attributes (weather, timeofday, scene); BDD100K's values only.
        """
        if self._closed:
            raise RuntimeError("Bdd100kWriter is closed")
        if not split or "/" in split or "\\" in split:
            raise ValueError(f"bad split name {split!r}")
        if not name or "/" in name or "\\" in name or name.endswith(".jpg"):
            raise ValueError(f"name must be a file stem without folder or .jpg, got {name!r}")
        frames = self._frames.setdefault(split, [])
        if any(f["name"] == f"{name}.jpg" for f in frames):
            raise ValueError(f"{name} was already added to {split}")
        size = jpeg_size(jpeg)
        if size is None:
            raise ValueError(f"{name}: jpeg is not a JPEG image")
        mask = np.asarray(drivable)
        if mask.dtype != np.uint8 or mask.ndim != 2:
            raise ValueError(f"{name}: drivable must be (H,W) uint8, got {mask.shape} {mask.dtype}")
        if (mask.shape[1], mask.shape[0]) != size:
            raise ValueError(f"{name}: drivable mask is {mask.shape[1]}x{mask.shape[0]}, the image "
                             f"{size[0]}x{size[1]}")
        if mask.size and mask.max() > DRIVABLE_BACKGROUND:
            raise ValueError(f"{name}: drivable values must be 0, 1 or 2")
        B = np.asarray(boxes, dtype=float).reshape(-1, 4)
        if not np.all(np.isfinite(B)) or np.any(B[:, 2] < B[:, 0]) or np.any(B[:, 3] < B[:, 1]):
            raise ValueError(f"{name}: boxes must be finite [x1, y1, x2, y2] with x2 ≥ x1, y2 ≥ y1")
        n = len(B)
        occ = _flags(occluded, n, "occluded")
        trunc = _flags(truncated, n, "truncated")
        cols = ["NA"] * n if colors is None else [str(c) for c in colors]
        if len(cols) != n or any(c not in LIGHT_COLORS for c in cols):
            raise ValueError(f"{name}: colors must be {n} of {', '.join(LIGHT_COLORS)}, got {colors!r}")
        ok, png = cv2.imencode(".png", mask)
        if not ok:
            raise RuntimeError(f"{name}: could not encode the drivable mask")

        img_path = image_dir(self.out_dir, split) / f"{name}.jpg"
        mask_path = drivable_dir(self.out_dir, split) / f"{name}.png"
        img_path.parent.mkdir(parents=True, exist_ok=True)
        mask_path.parent.mkdir(parents=True, exist_ok=True)
        img_path.write_bytes(bytes(jpeg))
        mask_path.write_bytes(png.tobytes())

        labels = []
        for k in range(n):
            label_id = self._next_id.get(split, 0)
            self._next_id[split] = label_id + 1
            x1, y1, x2, y2 = (float(v) for v in B[k])
            labels.append({
                "id": str(label_id),
                "category": TRAFFIC_LIGHT,
                "attributes": {"occluded": occ[k], "truncated": trunc[k], "trafficLightColor": cols[k]},
                "box2d": {"x1": x1, "y1": y1, "x2": x2, "y2": y2},
            })
        frames.append({"name": f"{name}.jpg", "attributes": _frame_attributes(attributes),
                       "timestamp": DET_TIMESTAMP, "labels": labels})

    def close(self) -> None:
        """Write ``labels/det_20/det_{split}.json`` for every split that got samples."""
        if self._closed:
            raise RuntimeError("Bdd100kWriter is already closed")
        for split in sorted(self._frames):
            path = labels_path(self.out_dir, split)
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.tmp")
            with open(tmp, "w", encoding="utf-8") as f:
                json.dump(self._frames[split], f, indent=1, allow_nan=False)
                f.write("\n")
            os.replace(tmp, path)
        self._closed = True
