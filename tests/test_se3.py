import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sparseloc.geometry import (
    as_matrix, as_pose3, error_statistics, inverse, matrices_from_xyz_ypr, pose, pose_error,
    retract, rot_to_ypr, skew, transform_points, ypr_to_rot,
)

angles = st.tuples(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))


@settings(max_examples=200, deadline=None)
@given(angles)
def test_ypr_matches_gtsam_and_round_trips(ypr):
    R = ypr_to_rot(np.array(ypr))
    np.testing.assert_allclose(R, gtsam.Rot3.Ypr(*ypr).matrix(), atol=1e-12)
    np.testing.assert_allclose(rot_to_ypr(R), gtsam.Rot3(R).ypr(), atol=1e-9)
    np.testing.assert_allclose(ypr_to_rot(rot_to_ypr(R)), R, atol=1e-9)


def test_ypr_is_intrinsic_zyx():
    # Yaw 90° then pitch 90° about the *new* y axis: the body x axis points straight down.
    R = ypr_to_rot(np.array([np.pi / 2, np.pi / 2, 0.0]))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 0, -1], atol=1e-12)
    # Roll about the body x axis after a yaw of 90° tilts the body y axis (world -x) upward.
    R = ypr_to_rot(np.array([np.pi / 2, 0.0, 0.3]))
    np.testing.assert_allclose(R @ [0, 1, 0], [-np.cos(0.3), 0, np.sin(0.3)], atol=1e-12)


def test_inverse_and_transform_against_numpy():
    rng = np.random.default_rng(0)
    M = matrices_from_xyz_ypr(rng.normal(size=(20, 3)) * 10, rng.uniform(-1, 1, size=(20, 3)))
    np.testing.assert_allclose(inverse(M), np.linalg.inv(M), atol=1e-12)
    p = rng.normal(size=(5, 3))
    T = as_pose3(M[3])
    expected = np.stack([T.transformFrom(x) for x in p])
    np.testing.assert_allclose(transform_points(T, p), expected, atol=1e-12)
    np.testing.assert_allclose(as_matrix(as_pose3(M[0])), M[0], atol=1e-12)


def test_retract_is_right_perturbation():
    T = pose(1, 2, 3, 0.3, -0.1, 0.2)
    xi = np.array([0.01, -0.02, 0.03, 0.1, 0.2, -0.3])
    expected = T.matrix() @ gtsam.Pose3.Expmap(xi).matrix()
    np.testing.assert_allclose(retract(T, xi).matrix(), expected, atol=1e-12)
    np.testing.assert_allclose(T.retract(xi).matrix(), expected, atol=1e-9)  # GTSAM agrees
    np.testing.assert_allclose(skew([1, 2, 3]) @ [4, 5, 6], np.cross([1, 2, 3], [4, 5, 6]))


def test_pose_error_in_ground_truth_vehicle_frame():
    # Car heading north (yaw 90°); the estimate is 0.3 m west and 1 m north of the truth:
    # west is the car's left (+lat), north is forward (+lon).
    gt = pose(10, 20, 0, yaw=np.pi / 2)
    est = pose(10 - 0.3, 21, 0.05, yaw=np.pi / 2 + np.radians(2))
    e = pose_error(gt, est)
    assert e.lon == pytest.approx(1.0)
    assert e.lat == pytest.approx(0.3)
    assert e.z == pytest.approx(0.05)
    assert np.degrees(e.yaw) == pytest.approx(2.0)
    assert e.pitch == pytest.approx(0.0, abs=1e-12) and e.roll == pytest.approx(0.0, abs=1e-12)


def test_pose_error_matches_gtsam_between_on_trajectories():
    rng = np.random.default_rng(1)
    G = matrices_from_xyz_ypr(rng.normal(size=(50, 3)) * 50, rng.uniform(-0.5, 0.5, (50, 3)))
    E = matrices_from_xyz_ypr(rng.normal(size=(50, 3)), rng.uniform(-0.1, 0.1, (50, 3))) 
    E = G @ E
    err = pose_error(G, E)
    for k in range(50):
        d = as_pose3(G[k]).between(as_pose3(E[k]))
        np.testing.assert_allclose([err.lon[k], err.lat[k], err.z[k]], d.translation(), atol=1e-9)
        np.testing.assert_allclose([err.yaw[k], err.pitch[k], err.roll[k]], d.rotation().ypr(),
                                   atol=1e-9)
    stats = error_statistics(err)
    A = np.column_stack([err.lon, err.lat, err.z, np.degrees(err.yaw), np.degrees(err.pitch),
                         np.degrees(err.roll)])
    for i, k in enumerate(("lon", "lat", "z", "yaw", "pitch", "roll")):
        assert stats["rmse"][k] == pytest.approx(float(np.sqrt((A[:, i] ** 2).mean())))
        assert stats["mae"][k] == pytest.approx(float(np.abs(A[:, i]).mean()))
    with pytest.raises(ValueError):
        pose_error(G, E[:3])
