"""The odometry file written beside a sequence (``odometry.txt``).

Format (text, one line per frame step, TUM-like column order)::

    # sparseloc odometry v1
    # columns: t_from t_to tx ty tz qx qy qz qw
    # ...
    # model: {"kind": "...", ...}          (optional: parameters of the noise model, JSON)
    # sigma: w1 w2 w3 v1 v2 v3             (optional: per-step std of [ω (rad), v (m)])
    0.0 0.5 4.99 0.01 0.0 0.0 0.0 0.0012 0.99999

Each line is the measured ``T_vehicle(t_from)_vehicle(t_to)``: translation in metres, rotation
as a unit quaternion with the scalar last; times in seconds. Numbers are written with ``repr``
so that reading gives back the same floats.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
from ..errors import InputError
from ..geometry import pose_matrix, quaternion_from_rotation
from .sequence import Odometry

ODOMETRY_FILENAME = "odometry.txt"
FORMAT_LINE = "# sparseloc odometry v1"
QUATERNION_TOLERANCE = 1e-3
_N_COLUMNS = 9


# --------------------------------------------------------------------------- writing


def _header(odom: Odometry, model: dict | None) -> list[str]:
    lines = [
        FORMAT_LINE,
        "# columns: t_from t_to tx ty tz qx qy qz qw",
        "# each line: measured relative motion T_vehicle(t_from)_vehicle(t_to) between two frames;",
        "# times in seconds, translation in metres (vehicle frame at t_from: x forward, y left, z up),",
        "# rotation as a unit quaternion, scalar last.",
    ]
    if model is not None:
        lines.append("# model: " + json.dumps(model, sort_keys=True, allow_nan=False))
    if odom.sigma is not None:
        lines.append("# sigma: " + " ".join(repr(float(s)) for s in np.asarray(odom.sigma)))
    return lines


def write_odometry(path: str | Path, odom: Odometry, *, model: dict | None = None) -> Path:
    """Write ``odom`` to ``path`` (atomically: a temporary file renamed at the end).

    Args:
        path: the file, usually ``<sequence root>/odometry.txt``.
        odom: M steps; ``deltas`` (M,4,4), ``t_from``/``t_to`` (M,), ``sigma`` (6,) or None.
        model: parameters of the noise model that produced the measurements (JSON-able), or None.

    Raises:
        ValueError: shapes that disagree, non-finite values, or times that do not increase.
    """
    path = Path(path)
    D = np.asarray(odom.deltas, dtype=float).reshape(-1, 4, 4)
    t0 = np.asarray(odom.t_from, dtype=float).reshape(-1)
    t1 = np.asarray(odom.t_to, dtype=float).reshape(-1)
    if not (len(D) == len(t0) == len(t1)):
        raise ValueError(f"odometry lengths differ: {len(t0)} t_from, {len(t1)} t_to, {len(D)} deltas")
    if not (np.all(np.isfinite(D)) and np.all(np.isfinite(t0)) and np.all(np.isfinite(t1))):
        raise ValueError("odometry holds non-finite values")
    if np.any(t1 <= t0) or np.any(np.diff(t0) <= 0) or np.any(np.diff(t1) <= 0):
        raise ValueError("odometry times must increase (t_to > t_from, both strictly increasing)")
    if odom.sigma is not None:
        sigma = np.asarray(odom.sigma, dtype=float)
        if sigma.shape != (6,) or not np.all(np.isfinite(sigma)) or np.any(sigma < 0):
            raise ValueError(f"odometry sigma must be 6 finite values ≥ 0, got {sigma!r}")
    q = quaternion_from_rotation(D[:, :3, :3]) if len(D) else np.zeros((0, 4))
    lines = _header(odom, model)
    for k in range(len(D)):
        w, x, y, z = (float(v) for v in q[k])
        vals = [float(t0[k]), float(t1[k]), *(float(v) for v in D[k, :3, 3]), x, y, z, w]
        lines.append(" ".join(repr(v) for v in vals))
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


# --------------------------------------------------------------------------- reading


def _read_lines(path: Path) -> list[str]:
    if not path.exists():
        raise InputError(path, "odometry file not found")
    if path.is_dir():
        raise InputError(path, "is a directory, not an odometry file")
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read odometry file: {e}") from None


def _parse_header(path: Path, lineno: int, line: str, out: dict) -> None:
    body = line[1:].strip()
    if body.startswith("model:"):
        try:
            model = json.loads(body[len("model:"):])
        except json.JSONDecodeError as e:
            raise InputError(path, f"line {lineno}: the model header is not valid JSON ({e})") from None
        if not isinstance(model, dict):
            raise InputError(path, f"line {lineno}: the model header must be a JSON object")
        out["model"] = model
    elif body.startswith("sigma:"):
        fields = body[len("sigma:"):].split()
        try:
            sigma = np.array([float(f) for f in fields])
        except ValueError:
            raise InputError(path, f"line {lineno}: sigma must be 6 numbers, got {' '.join(fields)!r}") from None
        if sigma.shape != (6,) or not np.all(np.isfinite(sigma)) or np.any(sigma < 0):
            raise InputError(path, f"line {lineno}: sigma must be 6 finite numbers ≥ 0 "
                                   f"(w1 w2 w3 v1 v2 v3), got {' '.join(fields)!r}")
        out["sigma"] = sigma


def _parse(path: Path) -> tuple[Odometry, dict | None]:
    header: dict = {}
    rows: list[tuple[int, list[float]]] = []
    for lineno, raw in enumerate(_read_lines(path), start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            _parse_header(path, lineno, line, header)
            continue
        fields = line.split()
        if len(fields) != _N_COLUMNS:
            raise InputError(path, f"line {lineno}: expected {_N_COLUMNS} columns "
                                   f"(t_from t_to tx ty tz qx qy qz qw), found {len(fields)}")
        try:
            vals = [float(f) for f in fields]
        except ValueError:
            raise InputError(path, f"line {lineno}: not a number in {line!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise InputError(path, f"line {lineno}: NaN or infinite value in {line!r}")
        t_from, t_to = vals[0], vals[1]
        if t_to <= t_from:
            raise InputError(path, f"line {lineno}: t_to {t_to!r} is not after t_from {t_from!r}")
        if rows and (t_from <= rows[-1][1][0] or t_to <= rows[-1][1][1]):
            raise InputError(path, f"line {lineno}: times do not increase "
                                   f"(t_from {t_from!r} after line {rows[-1][0]}'s {rows[-1][1][0]!r})")
        qn = math.sqrt(sum(v * v for v in vals[5:9]))
        if abs(qn - 1.0) > QUATERNION_TOLERANCE:
            raise InputError(path, f"line {lineno}: quaternion norm {qn:.6g} is not 1 "
                                   f"(tolerance {QUATERNION_TOLERANCE:g})")
        rows.append((lineno, vals))
    A = np.array([v for _, v in rows], dtype=float).reshape(-1, _N_COLUMNS)
    q_wxyz = np.concatenate([A[:, 8:9], A[:, 5:8]], axis=1)
    deltas = pose_matrix(A[:, 2:5], q_wxyz) if len(A) else np.zeros((0, 4, 4))
    odom = Odometry(t_from=A[:, 0].copy(), t_to=A[:, 1].copy(), deltas=deltas,
                    sigma=header.get("sigma"))
    return odom, header.get("model")


def read_odometry(path: str | Path) -> Odometry:
    """Read an odometry file written by :func:`write_odometry` (or by hand in the same format).

    Returns:
        :class:`Odometry` with M steps: ``t_from``, ``t_to`` (M,), ``deltas`` (M,4,4), ``sigma``
        (6,) from the ``# sigma:`` header or None.

    Raises:
        InputError: missing file, wrong column count, a non-number, NaN/inf, times that do not
            increase, or a quaternion whose norm is off 1 by more than ``QUATERNION_TOLERANCE``;
            the message names the file and the line.
    """
    return _parse(Path(path))[0]


def read_odometry_model(path: str | Path) -> dict | None:
    """The noise-model parameters of the ``# model:`` header of an odometry file, or None."""
    return _parse(Path(path))[1]


def read_odometry_and_model(path: str | Path) -> tuple[Odometry, dict | None]:
    """:func:`read_odometry` and :func:`read_odometry_model` in one pass over the file."""
    return _parse(Path(path))
