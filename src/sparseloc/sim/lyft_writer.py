"""Write a simulated drive in the Lyft Level 5 perception format (nuScenes-style JSON tables).

Layout, as in the real release::

    out_dir/images/<sample_data token>.jpeg   one JPEG per frame, written as it arrives
    out_dir/maps/map_raster.png               semantic prior raster (the ``map`` table's file)
    out_dir/odometry.txt                      measured odometry (sparseloc's addition)
    out_dir/data/<table>.json                 all 13 tables, written last by :meth:`close`

Every frame is a key-frame sample with one ``CAM_FRONT`` sample_data; frames are cut into scenes
of about ``scene_seconds``. Tokens are SHA-256 hex digests of (log name, table, index), so the same
input gives the same bytes. The raster follows the SDK's ``MapMask`` convention: pixel
(col, row) = (x / res, H - y / res), foreground 255 where the ego path is drawn when no raster is
given (world coordinates below 0 fall outside it).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np

from ..datasets.bdd100k import jpeg_size
from ..datasets.lyft import DEFAULT_JSON_DIR, DEFAULT_MAP_FILE, REQUIRED_TABLES, TABLE_NAMES
from ..datasets.odometry import ODOMETRY_FILENAME, write_odometry
from ..datasets.sequence import Odometry
from ..geometry import PinholeCamera, quaternion_from_rotation
from ..maps import GeoOrigin

CHANNEL = "CAM_FRONT"
MAP_RASTER_FILE = "maps/map_raster.png"
_MAX_RASTER_SIDE = 4096
_RASTER_MARGIN_M = 10.0
_PATH_WIDTH_M = 3.5


def make_token(*parts: object) -> str:
    """Deterministic 64-hex-digit token of its parts (like Lyft's SHA-256 tokens)."""
    return hashlib.sha256("/".join(str(p) for p in parts).encode("utf-8")).hexdigest()


def _floats(a) -> list:
    return [float(v) for v in np.asarray(a, dtype=float).ravel()]


def split_scenes(timestamps_us: list[int], scene_seconds: float) -> list[tuple[int, int]]:
    """Cut frames (sorted times, µs) into scenes: ``[start, stop)`` index ranges.

    A scene starts at a frame and takes every following frame less than ``scene_seconds``
    after it.
    """
    limit = scene_seconds * 1e6
    ranges, start = [], 0
    for i, t in enumerate(timestamps_us):
        if t - timestamps_us[start] >= limit:
            ranges.append((start, i))
            start = i
    ranges.append((start, len(timestamps_us)))
    return ranges


def draw_path_raster(xy: np.ndarray, resolution: float) -> np.ndarray:
    """(H,W) uint8 raster with the path ``xy`` (N,2) in world metres drawn as 255 on 0.

    Uses the SDK's map-mask convention (col = x / res, row = H - y / res); covers [0, max + 10 m]
    in x and y, at most 4096 pixels a side.
    """
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    hi = np.maximum(xy.max(axis=0) + _RASTER_MARGIN_M, 0.0) if len(xy) else np.zeros(2)
    W, H = (int(np.clip(math.ceil(v / resolution), 64, _MAX_RASTER_SIDE)) for v in hi)
    img = np.zeros((H, W), np.uint8)
    px = np.stack([xy[:, 0] / resolution, H - xy[:, 1] / resolution], axis=1)
    pts = np.round(np.clip(px, -1e5, 1e5)).astype(np.int32).reshape(-1, 1, 2)
    thickness = max(1, round(_PATH_WIDTH_M / resolution))
    if len(pts) > 1:
        cv2.polylines(img, [pts], False, 255, thickness=thickness, lineType=cv2.LINE_8)
    return img


def _write_json(path: Path, table: list[dict]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(table, f, indent=1, allow_nan=False)
        f.write("\n")
    os.replace(tmp, path)


class LyftWriter:
    """Writes one simulated drive (one log, one front camera) as a Lyft L5 perception dataset.

    Args:
        out_dir: dataset folder (created).
        camera: intrinsics, image size and ``T_vehicle_camera`` of ``CAM_FRONT``.
        map_origin: geographic origin of the world frame; stored in the log record.
        scene_seconds: length of a scene.
        log_name, location, vehicle: log record fields; ``log_name`` also seeds the tokens.
        map_raster: (H,W) or (H,W,3) RGB uint8 semantic-prior raster in the SDK's map-mask
            convention, or None to draw the ego path.
        map_raster_resolution: metres per pixel of the drawn raster.
        overwrite: replace a dataset already in ``out_dir`` (its tables and odometry are removed
            at once, so that an interrupted run never looks whole); without it such a folder is
            refused.
    """

    def __init__(self, out_dir: Path, camera: PinholeCamera, *, map_origin: GeoOrigin,
                 scene_seconds: float = 25.0, log_name: str = "sim-log",
                 location: str = "sim-city", vehicle: str = "sim-car",
                 map_raster: np.ndarray | None = None, map_raster_resolution: float = 0.1,
                 overwrite: bool = False):
        if not scene_seconds > 0:
            raise ValueError(f"scene_seconds must be > 0, got {scene_seconds}")
        if not map_raster_resolution > 0:
            raise ValueError(f"map_raster_resolution must be > 0, got {map_raster_resolution}")
        if map_raster is not None:
            map_raster = np.asarray(map_raster)
            if map_raster.dtype != np.uint8 or map_raster.ndim not in (2, 3) or \
                    (map_raster.ndim == 3 and map_raster.shape[2] != 3):
                raise ValueError("map_raster must be (H,W) or (H,W,3) uint8")
        self.out_dir = Path(out_dir)
        self.camera = camera
        self.map_origin = map_origin
        self.scene_seconds = float(scene_seconds)
        self.log_name = log_name
        self.location = location
        self.vehicle = vehicle
        self.map_raster = map_raster
        self.map_raster_resolution = float(map_raster_resolution)
        self._times_us: list[int] = []
        self._poses: list[np.ndarray] = []
        self._closed = False
        # Tables (and odometry) of an earlier run would make an interrupted one look whole.
        old = [self.out_dir / DEFAULT_JSON_DIR / f"{name}.json" for name in TABLE_NAMES]
        old.append(self.out_dir / ODOMETRY_FILENAME)
        old = [p for p in old if p.exists()]
        if old and not overwrite:
            raise FileExistsError(f"{self.out_dir} already holds a dataset ({old[0].name}, ...); "
                                  "pass overwrite=True to replace it")
        for p in old:
            p.unlink()
        (self.out_dir / "images").mkdir(parents=True, exist_ok=True)

    def _token(self, table: str, index: int = 0) -> str:
        return make_token(self.log_name, table, index)

    def image_filename(self, index: int) -> str:
        """Path (relative to ``out_dir``) of frame ``index``'s JPEG."""
        return f"images/{self._token('sample_data', index)}.jpeg"

    def add_frame(self, timestamp: float, T_world_vehicle: np.ndarray, jpeg: bytes) -> None:
        """Add the next frame and write its JPEG at once.

        Args:
            timestamp: seconds (stored as integer microseconds), after the previous frame's.
            T_world_vehicle: (4,4) ground-truth vehicle pose.
            jpeg: the encoded image, of the camera's size.
        """
        if self._closed:
            raise RuntimeError("LyftWriter is closed")
        if not math.isfinite(timestamp) or timestamp < 0:
            raise ValueError(f"timestamp must be finite and ≥ 0, got {timestamp}")
        t_us = round(float(timestamp) * 1e6)
        if self._times_us and t_us <= self._times_us[-1]:
            raise ValueError(f"timestamps must increase by at least 1 µs: {timestamp} after "
                             f"{self._times_us[-1] / 1e6}")
        T = np.asarray(T_world_vehicle, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_world_vehicle must be a finite 4x4 matrix, got shape {T.shape}")
        size = jpeg_size(jpeg)
        if size is None:
            raise ValueError("jpeg is not a JPEG image")
        if size != (self.camera.width, self.camera.height):
            raise ValueError(f"image is {size[0]}x{size[1]}, the camera "
                             f"{self.camera.width}x{self.camera.height}")
        (self.out_dir / self.image_filename(len(self._times_us))).write_bytes(bytes(jpeg))
        self._times_us.append(t_us)
        self._poses.append(T.copy())

    # ------------------------------------------------------------------ tables

    def _tables(self) -> dict[str, list[dict]]:
        n = len(self._times_us)
        cam = self.camera
        T_vc = cam.T_vehicle_camera.matrix()
        sensor_tok, calib_tok, log_tok = self._token("sensor"), self._token("calibrated_sensor"), self._token("log")
        map_tok = self._token("map")
        ranges = split_scenes(self._times_us, self.scene_seconds)
        scene_of = np.zeros(n, dtype=int)
        for k, (a, b) in enumerate(ranges):
            scene_of[a:b] = k
        q = quaternion_from_rotation(np.stack(self._poses)[:, :3, :3]).reshape(n, 4)

        ego_pose, sample, sample_data = [], [], []
        for i in range(n):
            a, b = ranges[scene_of[i]]
            ego_pose.append({
                "token": self._token("ego_pose", i),
                "timestamp": self._times_us[i],
                "rotation": _floats(q[i]),
                "translation": _floats(self._poses[i][:3, 3]),
            })
            sample.append({
                "token": self._token("sample", i),
                "timestamp": self._times_us[i],
                "scene_token": self._token("scene", scene_of[i]),
                "prev": self._token("sample", i - 1) if i > a else "",
                "next": self._token("sample", i + 1) if i + 1 < b else "",
            })
            sample_data.append({
                "token": self._token("sample_data", i),
                "sample_token": self._token("sample", i),
                "ego_pose_token": self._token("ego_pose", i),
                "calibrated_sensor_token": calib_tok,
                "timestamp": self._times_us[i],
                "fileformat": "jpeg",
                "is_key_frame": True,
                "height": cam.height,
                "width": cam.width,
                "filename": self.image_filename(i),
                "prev": self._token("sample_data", i - 1) if i > a else "",
                "next": self._token("sample_data", i + 1) if i + 1 < b else "",
            })
        scene = [{
            "token": self._token("scene", k),
            "name": f"{self.log_name}-scene-{k:04d}",
            "description": f"simulated drive {self.log_name}, "
                           f"{(self._times_us[b - 1] - self._times_us[a]) / 1e6:.1f} s",
            "log_token": log_tok,
            "nbr_samples": b - a,
            "first_sample_token": self._token("sample", a),
            "last_sample_token": self._token("sample", b - 1),
        } for k, (a, b) in enumerate(ranges)]
        date = datetime.fromtimestamp(self._times_us[0] / 1e6, tz=timezone.utc).date().isoformat()
        return {
            "category": [],
            "attribute": [],
            "visibility": [],
            "instance": [],
            "sensor": [{"token": sensor_tok, "channel": CHANNEL, "modality": "camera"}],
            "calibrated_sensor": [{
                "token": calib_tok,
                "sensor_token": sensor_tok,
                "translation": _floats(T_vc[:3, 3]),
                "rotation": _floats(quaternion_from_rotation(T_vc[:3, :3])),
                "camera_intrinsic": [_floats(row) for row in cam.K],
            }],
            "ego_pose": ego_pose,
            "log": [{
                "token": log_tok,
                "logfile": self.log_name,
                "vehicle": self.vehicle,
                "date_captured": date,
                "location": self.location,
                "map_origin": {"lat": float(self.map_origin.lat), "lon": float(self.map_origin.lon),
                               "alt": float(self.map_origin.alt)},
                "map_file": DEFAULT_MAP_FILE,
            }],
            "scene": scene,
            "sample": sample,
            "sample_data": sample_data,
            "sample_annotation": [],
            "map": [{"token": map_tok, "log_tokens": [log_tok], "filename": MAP_RASTER_FILE,
                     "category": "semantic_prior"}],
        }

    def _snap_odometry(self, odom: Odometry) -> Odometry:
        """The odometry with its times put on the frames' microsecond grid (as the reader sees them)."""
        frames = set(self._times_us)

        def snap(ts: np.ndarray, what: str) -> np.ndarray:
            us = [round(float(t) * 1e6) for t in np.asarray(ts, dtype=float)]
            off = [t for t, u in zip(ts, us) if u not in frames]
            if off:
                raise ValueError(f"odometry {what} {off[0]} is not the time of a frame")
            return np.array(us, dtype=float) / 1e6

        return Odometry(t_from=snap(odom.t_from, "t_from"), t_to=snap(odom.t_to, "t_to"),
                        deltas=np.asarray(odom.deltas, dtype=float), sigma=odom.sigma)

    def close(self, odometry: Odometry | None = None, *, odometry_model: dict | None = None) -> None:
        """Write the map raster, ``odometry.txt`` (when given) and, last, every JSON table."""
        if self._closed:
            raise RuntimeError("LyftWriter is already closed")
        if not self._times_us:
            raise ValueError("no frames were added")
        tables = self._tables()
        raster = self.map_raster
        if raster is None:
            raster = draw_path_raster(np.stack(self._poses)[:, :2, 3], self.map_raster_resolution)
        if raster.ndim == 3:
            raster = cv2.cvtColor(raster, cv2.COLOR_RGB2BGR)
        ok, png = cv2.imencode(".png", raster)
        if not ok:
            raise RuntimeError("could not encode the map raster")
        raster_path = self.out_dir / MAP_RASTER_FILE
        raster_path.parent.mkdir(parents=True, exist_ok=True)
        raster_path.write_bytes(png.tobytes())
        if odometry is not None:
            write_odometry(self.out_dir / ODOMETRY_FILENAME, self._snap_odometry(odometry),
                           model=odometry_model)
        tables_dir = self.out_dir / DEFAULT_JSON_DIR
        tables_dir.mkdir(parents=True, exist_ok=True)
        # The tables a reader needs go last, so that seeing them all means the write finished.
        order = [n for n in TABLE_NAMES if n not in REQUIRED_TABLES] + list(REQUIRED_TABLES)
        for name in order:
            _write_json(tables_dir / f"{name}.json", tables[name])
        self._closed = True
