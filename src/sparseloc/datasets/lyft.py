"""Reader of drive sequences in the Lyft Level 5 perception format (nuScenes-style JSON tables).

A dataset folder holds ``images/``, ``maps/`` and a folder of JSON tables (``data/`` as the
simulator writes it; the real releases call it e.g. ``train_data``). Each table is a JSON list of
records with a ``token``. What a sequence needs: ``sensor`` (channel, modality) →
``calibrated_sensor`` (``T_vehicle_camera`` as translation + quaternion [w,x,y,z],
``camera_intrinsic``) ← ``sample_data`` (one image, its ``ego_pose`` and ``sample``) →
``sample`` → ``scene`` → ``log``. Timestamps are in microseconds.

sparseloc's own additions, ignored by other tools: ``log["map_origin"]`` (the geographic origin
of the world frame: ``{"lat", "lon", "alt"}``) and ``log["map_file"]`` (the Lanelet2 map, relative
to the dataset folder), and ``odometry.txt`` beside the tables' folder.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..outdir import refuse_incomplete
from .jsonfile import read_json
from ..geometry import PinholeCamera
from ..maps import GeoOrigin
from ..geometry import pose_matrix
from .motion import model_from_header
from .odometry import ODOMETRY_FILENAME, read_odometry_and_model
from .sequence import Sequence

#: Every table of the format, in the order the SDK loads them.
TABLE_NAMES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
               "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")
#: Tables a sequence cannot be read without.
REQUIRED_TABLES = ("sensor", "calibrated_sensor", "ego_pose", "log", "scene", "sample",
                   "sample_data")
DEFAULT_JSON_DIR = "data"
DEFAULT_MAP_FILE = "map.osm"
#: Calibrations that differ by less than this (m, rad, px) count as one.
CALIBRATION_TOLERANCE = 1e-9
_MAX_LISTED = 5


# --------------------------------------------------------------------------- tables


def _load_table(json_dir: Path, name: str) -> list[dict]:
    path = json_dir / f"{name}.json"
    table = read_json(path, "table")
    if not isinstance(table, list) or not all(isinstance(r, dict) for r in table):
        raise InputError(path, "a table must be a JSON list of records (objects)")
    for i, rec in enumerate(table):
        if not isinstance(rec.get("token"), str):
            raise InputError(path, f"record {i} has no string 'token'")
    return table


def load_tables(json_dir: str | Path, names=REQUIRED_TABLES) -> dict[str, dict[str, dict]]:
    """Load the named tables of a folder of JSON tables as ``{table: {token: record}}``.

    Raises:
        InputError: the folder or a table is missing (the message lists every missing table and
            says that the dataset may not have been finished), malformed, or not a list of
            records with tokens.
    """
    json_dir = Path(json_dir)
    if not json_dir.is_dir():
        raise InputError(json_dir, "folder of JSON tables not found: the dataset is incomplete "
                                   "(its writer did not finish) or the tables are elsewhere "
                                   "(pass json_path)")
    missing = [n for n in names if not (json_dir / f"{n}.json").is_file()]
    if missing:
        raise InputError(json_dir, "incomplete dataset: missing table(s) "
                                   + ", ".join(f"{n}.json" for n in missing)
                                   + " (was the writer interrupted?)")
    out: dict[str, dict[str, dict]] = {}
    for name in names:
        records = _load_table(json_dir, name)
        by_token = {r["token"]: r for r in records}
        if len(by_token) != len(records):
            raise InputError(json_dir / f"{name}.json", "duplicate tokens")
        out[name] = by_token
    return out


def _field(tables_dir: Path, table: str, rec: dict, key: str):
    try:
        return rec[key]
    except KeyError:
        raise InputError(tables_dir / f"{table}.json",
                         f"record {rec.get('token')} has no '{key}'") from None


def _ref(tables: dict, tables_dir: Path, table: str, rec: dict, key: str, target: str) -> dict:
    token = _field(tables_dir, table, rec, key)
    try:
        return tables[target][token]
    except (KeyError, TypeError):
        raise InputError(tables_dir / f"{table}.json",
                         f"record {rec.get('token')}: {key} {token!r} is not in {target}.json") from None


def _vector(tables_dir: Path, table: str, rec: dict, key: str, n: int) -> np.ndarray:
    value = _field(tables_dir, table, rec, key)
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        v = np.zeros(0)
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise InputError(tables_dir / f"{table}.json",
                         f"record {rec.get('token')}: '{key}' must be {n} finite numbers, got {value!r}")
    return v


def _quaternion(tables_dir: Path, table: str, rec: dict, key: str = "rotation") -> np.ndarray:
    q = _vector(tables_dir, table, rec, key, 4)
    if not 0.5 < np.linalg.norm(q) < 1.5:
        raise InputError(tables_dir / f"{table}.json",
                         f"record {rec.get('token')}: '{key}' is not a unit quaternion [w, x, y, z]")
    return q


# --------------------------------------------------------------------------- selection


@dataclass(frozen=True)
class _Frame:
    timestamp_us: float
    token: str
    scene_token: str
    record: dict


def _chosen_scenes(tables: dict, tables_dir: Path, scenes: list[str] | None) -> list[str]:
    """Tokens of the chosen scenes (names or tokens; all by default)."""
    by_name: dict[str, str] = {}
    for tok, rec in tables["scene"].items():
        by_name.setdefault(str(rec.get("name", tok)), tok)
    if scenes is None:
        return list(tables["scene"])
    unknown = [s for s in scenes if s not in by_name and s not in tables["scene"]]
    if unknown:
        known = sorted(by_name)
        raise InputError(tables_dir / "scene.json",
                         f"unknown scene(s) {', '.join(map(repr, unknown))}; the dataset has "
                         f"{len(known)}: {', '.join(known[:_MAX_LISTED])}"
                         + (", ..." if len(known) > _MAX_LISTED else ""))
    return list(dict.fromkeys(by_name.get(s, s) for s in scenes))


def _channel_frames(tables: dict, tables_dir: Path, channel: str, scene_tokens: set[str],
                    key_frames_only: bool) -> list[_Frame]:
    sensors = {tok for tok, s in tables["sensor"].items() if s.get("channel") == channel}
    if not sensors:
        channels = sorted({str(s.get("channel")) for s in tables["sensor"].values()})
        raise InputError(tables_dir / "sensor.json",
                         f"unknown channel {channel!r}; the dataset has {', '.join(channels) or 'none'}")
    calibs = {tok for tok, c in tables["calibrated_sensor"].items() if c.get("sensor_token") in sensors}
    frames = []
    for tok, sd in tables["sample_data"].items():
        if sd.get("calibrated_sensor_token") not in calibs:
            continue
        if key_frames_only and not sd.get("is_key_frame", True):
            continue
        sample = _ref(tables, tables_dir, "sample_data", sd, "sample_token", "sample")
        scene_token = _field(tables_dir, "sample", sample, "scene_token")
        if scene_token not in scene_tokens:
            continue
        ts = _field(tables_dir, "sample_data", sd, "timestamp")
        if not isinstance(ts, (int, float)) or isinstance(ts, bool) or not math.isfinite(ts):
            raise InputError(tables_dir / "sample_data.json",
                             f"record {tok}: timestamp must be a number (microseconds), got {ts!r}")
        frames.append(_Frame(float(ts), tok, scene_token, sd))
    frames.sort(key=lambda f: (f.timestamp_us, f.token))
    return frames


def _check_timestamps(frames: list[_Frame], tables_dir: Path, channel: str) -> None:
    for a, b in zip(frames, frames[1:]):
        if a.timestamp_us == b.timestamp_us:
            raise InputError(tables_dir / "sample_data.json",
                             f"two {channel} frames share timestamp {a.timestamp_us:.0f} us "
                             f"(sample_data {a.token} and {b.token}); a sequence needs distinct times")


# --------------------------------------------------------------------------- camera


def _camera_of(tables: dict, tables_dir: Path, frame: _Frame) -> tuple[tuple, PinholeCamera]:
    sd = frame.record
    cs = _ref(tables, tables_dir, "sample_data", sd, "calibrated_sensor_token", "calibrated_sensor")
    K_raw = _field(tables_dir, "calibrated_sensor", cs, "camera_intrinsic")
    try:
        K = np.asarray(K_raw, dtype=float)
    except (TypeError, ValueError):
        K = np.zeros(0)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise InputError(tables_dir / "calibrated_sensor.json",
                         f"record {cs['token']}: camera_intrinsic must be a 3x3 matrix, got {K_raw!r}")
    t = _vector(tables_dir, "calibrated_sensor", cs, "translation", 3)
    q = _quaternion(tables_dir, "calibrated_sensor", cs)
    w, h = sd.get("width"), sd.get("height")
    if not (isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0):
        raise InputError(tables_dir / "sample_data.json",
                         f"record {sd['token']}: image width/height must be positive integers, "
                         f"got {w!r}x{h!r}")
    T = pose_matrix(t, q)
    try:
        camera = PinholeCamera(K, w, h, T)
    except ValueError as e:
        raise InputError(tables_dir / "calibrated_sensor.json", f"record {cs['token']}: {e}") from None
    key = (w, h, np.concatenate([K.ravel(), T[:3].ravel()]))
    return key, camera


def _single_camera(tables: dict, tables_dir: Path, frames: list[_Frame], channel: str,
                   scene_names: dict[str, str]) -> PinholeCamera:
    groups: list[tuple[tuple, PinholeCamera, set[str]]] = []
    cache: dict[tuple[str, object, object], int] = {}
    for f in frames:
        ck = (f.record.get("calibrated_sensor_token"), f.record.get("width"), f.record.get("height"))
        if ck not in cache:
            key, cam = _camera_of(tables, tables_dir, f)
            for i, (gk, _, _) in enumerate(groups):
                if gk[:2] == key[:2] and np.allclose(gk[2], key[2], rtol=0, atol=CALIBRATION_TOLERANCE):
                    cache[ck] = i
                    break
            else:
                groups.append((key, cam, set()))
                cache[ck] = len(groups) - 1
        groups[cache[ck]][2].add(scene_names[f.scene_token])
    if len(groups) > 1:
        desc = "; ".join(f"{g[0][0]}x{g[0][1]} in scene(s) {_some(sorted(g[2]), 3)}"
                         for g in groups[:_MAX_LISTED])
        raise InputError(tables_dir / "calibrated_sensor.json",
                         f"the chosen {channel} frames use {len(groups)} different calibrations "
                         f"({desc}); choose scenes with one calibration (scenes=[...])")
    return groups[0][1]


def _some(names: list[str], k: int) -> str:
    return ", ".join(names[:k]) + (f" (+{len(names) - k} more)" if len(names) > k else "")


# --------------------------------------------------------------------------- log extras


def _log_extras(root: Path, tables: dict, tables_dir: Path, scene_tokens: list[str]
                ) -> tuple[GeoOrigin | None, Path | None]:
    logs = []
    for tok in scene_tokens:
        log = _ref(tables, tables_dir, "scene", tables["scene"][tok], "log_token", "log")
        if log not in logs:
            logs.append(log)
    origins = set()
    for log in logs:
        mo = log.get("map_origin")
        if mo is None:
            continue
        try:
            origin = GeoOrigin(lat=float(mo["lat"]), lon=float(mo["lon"]), alt=float(mo.get("alt", 0.0)))
        except (TypeError, KeyError, ValueError):
            raise InputError(tables_dir / "log.json",
                             f"record {log['token']}: map_origin must be {{'lat', 'lon', 'alt'}}, "
                             f"got {mo!r}") from None
        if not all(math.isfinite(v) for v in (origin.lat, origin.lon, origin.alt)):
            raise InputError(tables_dir / "log.json", f"record {log['token']}: non-finite map_origin")
        origins.add(origin)
    if len(origins) > 1:
        raise InputError(tables_dir / "log.json",
                         "the chosen scenes come from logs with different map origins; choose "
                         "scenes of one map (scenes=[...])")
    map_files = {str(log["map_file"]) for log in logs if log.get("map_file")}
    if len(map_files) > 1:
        raise InputError(tables_dir / "log.json",
                         f"the chosen scenes name different maps ({', '.join(sorted(map_files))})")
    map_path = None
    candidates = [root / m for m in map_files] + [root / DEFAULT_MAP_FILE]
    for c in candidates:
        if c.is_file():
            map_path = c
            break
    return (origins.pop() if origins else None), map_path


# --------------------------------------------------------------------------- the reader


def read_lyft_sequence(root: str | Path, json_path: str | Path | None = None, *,
                       channel: str = "CAM_FRONT", scenes: list[str] | None = None,
                       key_frames_only: bool = False) -> Sequence:
    """Read one camera channel of a Lyft Level 5 (perception) dataset as one :class:`Sequence`.

    The channel's images of the chosen scenes are stitched into one drive ordered by time;
    ``Sequence.scene[i]`` is the index of frame i's scene among the chosen scenes that have
    frames of the channel, ordered by their first frame's time (see :func:`list_scenes`).

    Args:
        root: dataset folder (``filename`` fields of the tables are relative to it).
        json_path: folder of the JSON tables; default ``root/data``.
        channel: sensor channel, e.g. ``CAM_FRONT``.
        scenes: scene names (or tokens) to read; default all.
        key_frames_only: keep only sample_data records marked ``is_key_frame``.

    Returns:
        Sequence with N frames: timestamps (N,) s, absolute image paths, the one camera,
        ``T_world_vehicle`` (N,4,4) from the ego poses, scene (N,), odometry from
        ``root/odometry.txt`` when present (with the noise model its header states), map origin from the log, map path from the log's
        ``map_file`` or ``root/map.osm`` when that file exists.

    Raises:
        InputError: missing folder or tables, malformed JSON (naming the table file), broken
            references, an unknown channel or scene, no frames, duplicate timestamps, more than
            one calibration among the chosen frames, missing image files.
    """
    root = Path(root).absolute()
    if not root.is_dir():
        raise InputError(root, "dataset folder not found")
    refuse_incomplete(root)
    tables_dir = Path(json_path).absolute() if json_path is not None else root / DEFAULT_JSON_DIR
    tables = load_tables(tables_dir)

    chosen = _chosen_scenes(tables, tables_dir, scenes)
    scene_names = {tok: str(tables["scene"][tok].get("name", tok)) for tok in chosen}
    frames = _channel_frames(tables, tables_dir, channel, set(chosen), key_frames_only)
    if not frames:
        raise InputError(tables_dir / "sample_data.json",
                         f"no {channel} images in the chosen scene(s) "
                         f"({', '.join(scene_names.values()) or 'the dataset has no scenes'})")
    # Scenes with frames, in the order of their first frame (frames are sorted by time).
    scene_tokens = list(dict.fromkeys(f.scene_token for f in frames))
    scene_index = {tok: i for i, tok in enumerate(scene_tokens)}
    _check_timestamps(frames, tables_dir, channel)
    camera = _single_camera(tables, tables_dir, frames, channel, scene_names)

    images, translations, rotations = [], [], []
    for f in frames:
        fn = _field(tables_dir, "sample_data", f.record, "filename")
        images.append(root / str(fn))
        ego = _ref(tables, tables_dir, "sample_data", f.record, "ego_pose_token", "ego_pose")
        translations.append(_vector(tables_dir, "ego_pose", ego, "translation", 3))
        rotations.append(_quaternion(tables_dir, "ego_pose", ego))
    missing = [p for p in images if not p.is_file()]
    if missing:
        shown = ", ".join(str(p.relative_to(root)) for p in missing[:_MAX_LISTED])
        raise InputError(root, f"{len(missing)} of {len(images)} {channel} image file(s) missing: "
                               f"{shown}" + (", ..." if len(missing) > _MAX_LISTED else ""))

    odom_path = root / ODOMETRY_FILENAME
    odometry, model = read_odometry_and_model(odom_path) if odom_path.is_file() else (None, None)
    map_origin, map_path = _log_extras(root, tables, tables_dir, scene_tokens)
    return Sequence(
        root=root,
        timestamps=np.array([f.timestamp_us for f in frames], dtype=float) / 1e6,
        images=images,
        camera=camera,
        T_world_vehicle=pose_matrix(np.array(translations), np.array(rotations)),
        scene=np.array([scene_index[f.scene_token] for f in frames], dtype=np.int64),
        odometry=odometry,
        odometry_model=model_from_header(model),
        map_path=map_path,
        map_origin=map_origin,
    )


def list_scenes(root: str | Path, json_path: str | Path | None = None, *,
                channel: str = "CAM_FRONT") -> list[str]:
    """Names of the scenes with frames of ``channel``, in time order: ``Sequence.scene`` indexes it
    when all scenes are read."""
    root = Path(root).absolute()
    tables_dir = Path(json_path).absolute() if json_path is not None else root / DEFAULT_JSON_DIR
    tables = load_tables(tables_dir, ("sensor", "calibrated_sensor", "scene", "sample", "sample_data"))
    frames = _channel_frames(tables, tables_dir, channel, set(tables["scene"]), False)
    order = dict.fromkeys(f.scene_token for f in frames)
    return [str(tables["scene"][t].get("name", t)) for t in order]
