"""Reader of perception training data in the BDD100K layout (images, det_20 labels, drivable masks).

Layout, as in the real release::

    root/images/100k/{train,val}/<name>.jpg
    root/labels/det_20/det_{train,val}.json
    root/labels/drivable/masks/{train,val}/<name>.png

``det_{split}.json`` is a list of frames ``{"name": "<name>.jpg", "attributes": {"weather",
"timeofday", "scene"}, "timestamp": 10000, "labels": [{"id", "category", "attributes":
{"occluded", "truncated", "trafficLightColor"}, "box2d": {"x1", "y1", "x2", "y2"}}]}``; ``labels``
may be missing or null for frames without objects. Only ``traffic light`` labels are read. A
drivable mask is single-channel uint8: 0 direct drivable, 1 alternative drivable, 2 background.
"""

from __future__ import annotations

import math
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..outdir import refuse_incomplete
from .jsonfile import read_json

TRAFFIC_LIGHT = "traffic light"
LIGHT_COLORS = ("G", "Y", "R", "NA")
DRIVABLE_DIRECT, DRIVABLE_ALTERNATIVE, DRIVABLE_BACKGROUND = 0, 1, 2
#: Frame attribute values of BDD100K.
WEATHER = ("clear", "overcast", "partly cloudy", "rainy", "snowy", "foggy", "undefined")
TIMEOFDAY = ("daytime", "night", "dawn/dusk", "undefined")
SCENE = ("city street", "highway", "residential", "parking lot", "gas stations", "tunnel",
         "undefined")
FRAME_ATTRIBUTES = {"weather": WEATHER, "timeofday": TIMEOFDAY, "scene": SCENE}
DEFAULT_ATTRIBUTES = {"weather": "clear", "timeofday": "daytime", "scene": "city street"}
DET_TIMESTAMP = 10000
_MAX_LISTED = 5


# --------------------------------------------------------------------------- paths


def image_dir(root: str | Path, split: str) -> Path:
    return Path(root) / "images" / "100k" / split


def labels_path(root: str | Path, split: str) -> Path:
    return Path(root) / "labels" / "det_20" / f"det_{split}.json"


def drivable_dir(root: str | Path, split: str) -> Path:
    return Path(root) / "labels" / "drivable" / "masks" / split


# --------------------------------------------------------------------------- image headers


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's frame header, or None when ``data`` is not a JPEG."""
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2:i + 4])
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 9 > len(data):
                return None
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return (w, h)
        if marker == 0xD9 or length < 2:
            return None
        i += 2 + length
    return None


def png_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR, or None when ``data`` is not a PNG."""
    if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        return None
    w, h = struct.unpack(">II", data[16:24])
    return (w, h)


def decode_image(path: Path, flags: int) -> np.ndarray:
    """Decode an image file; InputError naming it when it is missing, truncated or corrupt."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, "image file not found") from None
    except OSError as e:
        raise InputError(path, f"cannot read image: {e}") from None
    if data[:2] == b"\xff\xd8" and b"\xff\xd9" not in data[-1024:]:
        raise InputError(path, "truncated or corrupt JPEG (no end-of-image marker)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags) if data else None
    if img is None:
        raise InputError(path, "unreadable or corrupt image")
    return img


# --------------------------------------------------------------------------- samples


@dataclass(frozen=True)
class BddSample:
    """One frame of a BDD100K split.

    Attributes:
        name: image file stem (``<name>.jpg`` in the labels).
        image_path: absolute path of the JPEG.
        drivable_path: its drivable-area mask, or None when the split has none for it.
        boxes: (N,4) float32 traffic-light boxes [x1, y1, x2, y2] in pixels.
        occluded: (N,) bool.
        colors: N light colours, "G", "Y", "R" or "NA".
        attributes: frame attributes (weather, timeofday, scene).
        truncated: (N,) bool.
    """

    name: str
    image_path: Path
    drivable_path: Path | None
    boxes: np.ndarray
    occluded: np.ndarray
    colors: list[str]
    attributes: dict
    truncated: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def __len__(self) -> int:
        return len(self.boxes)


def _parse_lights(path: Path, i: int, labels) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    if labels is None:
        labels = []
    if not isinstance(labels, list):
        raise InputError(path, f"frame {i}: 'labels' must be a list")
    boxes, occ, trunc, colors = [], [], [], []
    for lab in labels:
        if not isinstance(lab, dict) or lab.get("category") != TRAFFIC_LIGHT or "box2d" not in lab:
            continue
        b = lab["box2d"]
        try:
            box = [float(b[k]) for k in ("x1", "y1", "x2", "y2")]
        except (TypeError, KeyError, ValueError):
            raise InputError(path, f"frame {i}, label {lab.get('id')}: box2d needs numbers "
                                   f"x1, y1, x2, y2, got {b!r}") from None
        if not all(math.isfinite(v) for v in box) or box[2] < box[0] or box[3] < box[1]:
            raise InputError(path, f"frame {i}, label {lab.get('id')}: bad box2d {b!r}")
        attrs = lab.get("attributes") or {}
        color = attrs.get("trafficLightColor", "NA")
        if not isinstance(color, str):
            raise InputError(path, f"frame {i}, label {lab.get('id')}: trafficLightColor must be "
                                   f"a string, got {color!r}")
        boxes.append(box)
        occ.append(bool(attrs.get("occluded", False)))
        trunc.append(bool(attrs.get("truncated", False)))
        colors.append(color)
    return (np.array(boxes, dtype=np.float32).reshape(-1, 4), np.array(occ, dtype=bool),
            np.array(trunc, dtype=bool), colors)


def _load_frames(path: Path) -> list:
    if not path.is_file():
        raise InputError(path, "detection labels file not found")
    frames = read_json(path, "labels")
    if not isinstance(frames, list):
        raise InputError(path, "det labels must be a JSON list of frames")
    return frames


def _listing(folder: Path) -> set[str]:
    with os.scandir(folder) as it:
        return {e.name for e in it if e.is_file()}


class Bdd100kSet:
    """One split of a BDD100K-layout folder: traffic-light boxes and drivable-area masks.

    Args:
        root: folder holding ``images/`` and ``labels/``.
        split: ``train`` or ``val`` (any split name whose files exist).
        require_drivable: keep only the labelled images that have a drivable mask (for the
            multi-task training); the others are counted in ``skipped_without_drivable``. With
            False every labelled image is kept and ``drivable_path`` is None where there is none.

    Raises:
        InputError: missing root, split folder or labels file; malformed labels; images the
            labels name that are not there; no drivable masks when they are required.
    """

    def __init__(self, root: str | Path, split: str, *, require_drivable: bool = True):
        self.root = Path(root).absolute()
        self.split = split
        if not self.root.is_dir():
            raise InputError(self.root, "BDD100K folder not found")
        refuse_incomplete(self.root)
        img_dir = image_dir(self.root, split)
        if not img_dir.is_dir():
            raise InputError(img_dir, f"split {split!r} not found (no image folder)")
        lab_path = labels_path(self.root, split)
        frames = _load_frames(lab_path)
        mask_dir = drivable_dir(self.root, split)
        if require_drivable and not mask_dir.is_dir():
            raise InputError(mask_dir, f"no drivable-area masks for split {split!r}")
        images = _listing(img_dir)
        masks = _listing(mask_dir) if mask_dir.is_dir() else set()

        samples: list[BddSample] = []
        seen: set[str] = set()
        missing: list[str] = []
        self.skipped_without_drivable = 0
        for i, fr in enumerate(frames):
            if not isinstance(fr, dict) or not isinstance(fr.get("name"), str):
                raise InputError(lab_path, f"frame {i} has no string 'name'")
            fname = fr["name"]
            stem = fname[:-4] if fname.endswith(".jpg") else os.path.splitext(fname)[0]
            if fname in seen:
                raise InputError(lab_path, f"frame {i}: image {fname} is listed twice")
            seen.add(fname)
            if fname not in images:
                missing.append(fname)
                continue
            has_mask = f"{stem}.png" in masks
            if require_drivable and not has_mask:
                self.skipped_without_drivable += 1
                continue
            boxes, occ, trunc, colors = _parse_lights(lab_path, i, fr.get("labels"))
            attrs = fr.get("attributes") or {}
            if not isinstance(attrs, dict):
                raise InputError(lab_path, f"frame {i}: 'attributes' must be an object")
            samples.append(BddSample(
                name=stem, image_path=img_dir / fname,
                drivable_path=mask_dir / f"{stem}.png" if has_mask else None,
                boxes=boxes, occluded=occ, colors=colors, attributes=dict(attrs), truncated=trunc))
        if missing:
            raise InputError(img_dir, f"{len(missing)} image(s) named in {lab_path.name} are missing: "
                                      + ", ".join(missing[:_MAX_LISTED])
                                      + (", ..." if len(missing) > _MAX_LISTED else ""))
        labelled = {os.path.splitext(n)[0] for n in seen}
        #: drivable masks of this split whose image has no detection labels (not used).
        self.masks_without_labels = sum(1 for m in masks
                                        if m.endswith(".png") and m[:-4] not in labelled)
        self.samples = samples
        self.image_dir, self.labels_path, self.drivable_dir = img_dir, lab_path, mask_dir

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> BddSample:
        return self.samples[i]

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.samples]

    def load_image(self, i: int) -> np.ndarray:
        """(H,W,3) uint8 RGB image of sample ``i``."""
        img = decode_image(self.samples[i].image_path, cv2.IMREAD_COLOR)
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def load_drivable(self, i: int) -> np.ndarray:
        """(H,W) uint8 drivable mask of sample ``i`` (0 direct, 1 alternative, 2 background).

        Raises:
            InputError: no mask, an unreadable one, one not single-channel uint8, values other
                than 0/1/2, or a size other than its image's.
        """
        s = self.samples[i]
        if s.drivable_path is None:
            raise InputError(self.drivable_dir / f"{s.name}.png", "no drivable mask for this image")
        path = s.drivable_path
        m = decode_image(path, cv2.IMREAD_UNCHANGED)
        if m.ndim == 3 and m.shape[2] >= 3 and np.array_equal(m[..., 0], m[..., 1]) \
                and np.array_equal(m[..., 0], m[..., 2]):
            m = np.ascontiguousarray(m[..., 0])
        if m.ndim != 2 or m.dtype != np.uint8:
            raise InputError(path, f"drivable mask must be single-channel 8-bit, got shape "
                                   f"{m.shape} {m.dtype}")
        if m.max(initial=0) > DRIVABLE_BACKGROUND:
            bad = [int(v) for v in np.unique(m) if v > DRIVABLE_BACKGROUND]
            raise InputError(path, f"drivable mask values must be 0, 1 or 2; found "
                                   f"{', '.join(map(str, bad[:_MAX_LISTED]))}")
        size = _file_size(s.image_path)
        if size is not None and size != (m.shape[1], m.shape[0]):
            raise InputError(path, f"drivable mask is {m.shape[1]}x{m.shape[0]} but its image "
                                   f"{s.image_path.name} is {size[0]}x{size[1]}")
        return m


def _file_size(path: Path) -> tuple[int, int] | None:
    """(width, height) of a JPEG or PNG file from its header, or None if not recognised."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(path, f"cannot read image: {e}") from None
    return jpeg_size(data) or png_size(data)
