"""odometry.txt: exact round trip, header, and clear errors for bad files."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sparseloc.datasets import Odometry, read_odometry, read_odometry_model, write_odometry
from sparseloc.geometry import quaternion_from_rotation, rotation_from_quaternion
from sparseloc.errors import InputError
from sparseloc.geometry import matrices_from_xyz_ypr

SIGMA = np.array([1e-3, 2e-3, 3e-3, 0.05, 0.02, 0.01])


def _odom(n: int = 12, seed: int = 0, sigma=SIGMA) -> Odometry:
    rng = np.random.default_rng(seed)
    t = 1.557e9 + np.cumsum(rng.uniform(0.05, 0.2, n + 1))
    D = matrices_from_xyz_ypr(rng.normal(0, 2, (n, 3)), rng.uniform(-3, 3, (n, 3)))
    return Odometry(t_from=t[:-1], t_to=t[1:], deltas=D, sigma=sigma)


def test_round_trip_is_exact_in_times_and_close_in_poses(tmp_path):
    odom = _odom()
    path = write_odometry(tmp_path / "odometry.txt", odom, model={"kind": "gaussian", "seed": 7})
    back = read_odometry(path)
    np.testing.assert_array_equal(back.t_from, odom.t_from)
    np.testing.assert_array_equal(back.t_to, odom.t_to)
    np.testing.assert_allclose(back.deltas, odom.deltas, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(back.sigma, SIGMA)
    assert read_odometry_model(path) == {"kind": "gaussian", "seed": 7}
    text = path.read_text()
    assert text.startswith("# sparseloc odometry v1\n")
    assert "# sigma: 0.001 0.002 0.003 0.05 0.02 0.01\n" in text
    assert '# model: {"kind": "gaussian", "seed": 7}\n' in text
    rows = [line.split() for line in text.splitlines() if not line.startswith("#")]
    assert len(rows) == 12 and all(len(r) == 9 for r in rows)
    # TUM-like order: translation then quaternion with the scalar last
    assert float(rows[0][2]) == odom.deltas[0, 0, 3]
    q = np.array([float(v) for v in rows[0][5:]])
    np.testing.assert_allclose(rotation_from_quaternion(np.r_[q[3], q[:3]]), odom.deltas[0, :3, :3], atol=1e-14)


def test_without_sigma_model_or_steps(tmp_path):
    path = write_odometry(tmp_path / "o.txt", _odom(sigma=None))
    assert read_odometry(path).sigma is None and read_odometry_model(path) is None
    empty = Odometry(t_from=np.zeros(0), t_to=np.zeros(0), deltas=np.zeros((0, 4, 4)))
    back = read_odometry(write_odometry(tmp_path / "e.txt", empty))
    assert len(back) == 0 and back.deltas.shape == (0, 4, 4)


def test_same_input_same_bytes(tmp_path):
    a = write_odometry(tmp_path / "a.txt", _odom(seed=3), model={"b": 1, "a": [0.5]})
    b = write_odometry(tmp_path / "b.txt", _odom(seed=3), model={"a": [0.5], "b": 1})
    assert a.read_bytes() == b.read_bytes()


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-np.pi, np.pi), min_size=3, max_size=3))
def test_quaternion_helpers_invert_each_other(ypr):
    R = matrices_from_xyz_ypr(np.zeros(3), np.array(ypr))[:3, :3]
    q = quaternion_from_rotation(R)
    assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-15
    np.testing.assert_allclose(rotation_from_quaternion(q), R, atol=1e-14)


HEADER = "# sparseloc odometry v1\n"
GOOD = "0.0 0.5 1.0 0.0 0.0 0.0 0.0 0.0 1.0\n"


@pytest.mark.parametrize("body, line, words", [
    (GOOD + "0.5 1.0 1.0 0.0 0.0 0.0 0.0 1.0\n", 3, "columns"),
    (GOOD + "0.5 1.0 nan 0.0 0.0 0.0 0.0 0.0 1.0\n", 3, "NaN"),
    (GOOD + "0.5 1.0 inf 0.0 0.0 0.0 0.0 0.0 1.0\n", 3, "infinite"),
    (GOOD + "0.5 1.0 x 0.0 0.0 0.0 0.0 0.0 1.0\n", 3, "not a number"),
    (GOOD + "0.0 1.0 1.0 0.0 0.0 0.0 0.0 0.0 1.0\n", 3, "do not increase"),
    ("0.5 0.5 1.0 0.0 0.0 0.0 0.0 0.0 1.0\n", 2, "not after"),
    (GOOD + "0.5 1.0 1.0 0.0 0.0 0.0 0.0 0.1 0.9\n", 3, "quaternion norm"),
    ("# sigma: 1 2 3\n" + GOOD, 2, "sigma"),
    ("# model: {oops\n" + GOOD, 2, "JSON"),
])
def test_bad_lines_name_file_and_line(tmp_path, body, line, words):
    path = tmp_path / "odometry.txt"
    path.write_text(HEADER + body)
    with pytest.raises(InputError) as e:
        read_odometry(path)
    assert e.value.source == str(path)
    assert f"line {line}:" in e.value.problem and words in e.value.problem


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_odometry(tmp_path / "none.txt")


def test_hand_written_quaternions_within_tolerance_are_normalised(tmp_path):
    path = tmp_path / "odometry.txt"
    path.write_text(HEADER + "0.0 0.5 1.0 0.0 0.0 0.0 0.0 0.0998 0.995\n")  # |q| = 0.99999...
    R = read_odometry(path).deltas[0, :3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)


def test_writer_rejects_inconsistent_odometry(tmp_path):
    o = _odom()
    with pytest.raises(ValueError, match="increase"):
        write_odometry(tmp_path / "o.txt", Odometry(o.t_to, o.t_from, o.deltas))
    with pytest.raises(ValueError, match="lengths"):
        write_odometry(tmp_path / "o.txt", Odometry(o.t_from[:-1], o.t_to, o.deltas))
    assert not (tmp_path / "o.txt").exists()
