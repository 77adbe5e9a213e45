import cv2
import numpy as np
import pytest

from sparseloc.geometry import PinholeCamera, forward_camera_extrinsic, pose, retract


def make_camera(skew: float = 0.0) -> PinholeCamera:
    K = np.array([[520.0, skew, 321.3], [0.0, 515.0, 178.6], [0.0, 0.0, 1.0]])
    return PinholeCamera(K, 640, 360, forward_camera_extrinsic(1.6, 0.1, 1.45, pitch_down=0.05,
                                                               yaw=0.02))


def random_scene(rng, n=200):
    T = pose(*rng.normal(size=3) * 20, yaw=rng.uniform(-np.pi, np.pi),
             pitch=rng.uniform(-0.1, 0.1), roll=rng.uniform(-0.1, 0.1))
    local = np.column_stack([rng.uniform(3, 60, n), rng.uniform(-15, 15, n), rng.uniform(-2, 5, n)])
    return T, np.stack([T.transformFrom(p) for p in local])


def test_extrinsic_axes():
    T = forward_camera_extrinsic(1.5, 0.0, 1.5)
    R = T.rotation().matrix()
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0], atol=1e-12)   # optical axis = forward
    np.testing.assert_allclose(R @ [1, 0, 0], [0, -1, 0], atol=1e-12)  # image right = vehicle right
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, -1], atol=1e-12)  # image down = vehicle down
    # pitched down: the optical axis points below the horizon
    assert (forward_camera_extrinsic(pitch_down=0.1).rotation().matrix() @ [0, 0, 1])[2] < 0


def test_projection_matches_opencv():
    # OpenCV's projectPoints has no skew term, so compare a zero-skew camera with it ...
    rng = np.random.default_rng(2)
    cam = make_camera()
    T, X = random_scene(rng)
    proj = cam.project(X, T)
    T_cw = np.linalg.inv(T.matrix() @ cam.T_vehicle_camera.matrix())
    rvec, _ = cv2.Rodrigues(T_cw[:3, :3])
    uv_cv, _ = cv2.projectPoints(X, rvec, T_cw[:3, 3], cam.K, None)
    front = proj.depth > 0
    np.testing.assert_allclose(proj.uv[front], uv_cv[front, 0], atol=1e-8)
    np.testing.assert_allclose(proj.depth, (X @ T_cw[:3, :3].T + T_cw[:3, 3])[:, 2], atol=1e-9)


def test_projection_with_skew_matches_homogeneous_product():
    # ... and a skewed one with the plain homogeneous product K · [R | t] · X.
    rng = np.random.default_rng(4)
    cam = make_camera(skew=0.7)
    T, X = random_scene(rng)
    T_cw = np.linalg.inv(T.matrix() @ cam.T_vehicle_camera.matrix())
    h = (cam.K @ (T_cw[:3] @ np.column_stack([X, np.ones(len(X))]).T)).T
    proj = cam.project(X, T)
    front = proj.depth > 0
    np.testing.assert_allclose(proj.uv[front], (h[:, :2] / h[:, 2:])[front], atol=1e-8)


def test_validity_mask():
    cam = PinholeCamera.from_fov(640, 360, 90.0)
    T = pose()
    # ahead on the optical axis (camera at x=1.5, z=1.5), behind, far left, near the edge
    X = np.array([[20.0, 0.0, 1.5], [-20.0, 0.0, 1.5], [20.0, 40.0, 1.5], [1.55, 0.0, 1.5]])
    p = cam.project(X, T)
    assert p.valid.tolist() == [True, False, False, False]
    # 3 px inside the right edge (u = 636.5 of [-0.5, 639.5]): valid, but not with a 5 px margin
    edge = np.array([[21.5, -20.0 * (636.5 - 319.5) / 320.0, 1.5]])
    assert cam.project(edge, T).uv[0, 0] == pytest.approx(636.5, abs=1e-9)
    assert cam.project(edge, T).valid[0]
    assert not cam.project(edge, T, margin=5).valid[0]
    assert np.all(np.isfinite(p.uv))


@pytest.mark.parametrize("seed", range(5))
def test_pose_jacobian_matches_finite_differences(seed):
    rng = np.random.default_rng(seed)
    cam = make_camera(skew=0.3 * seed)
    T, X = random_scene(rng, 100)
    proj = cam.project(X, T, jacobian=True)
    h = 1e-6
    J_fd = np.zeros_like(proj.jacobian)
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        up = cam.project(X, retract(T, d)).uv
        dn = cam.project(X, retract(T, -d)).uv
        J_fd[:, :, k] = (up - dn) / (2 * h)
    m = proj.depth > 1.0
    J, F = proj.jacobian[m], J_fd[m]
    scale = np.abs(J).max(axis=2, keepdims=True)
    assert np.all(np.abs(J - F) <= 1e-6 * scale), np.abs(J - F).max()


@pytest.mark.parametrize("seed", range(3))
def test_pullback_and_single_point_match_the_jacobian(seed):
    # pullback(g) = g · J without forming J, and project_point = project of one point; J itself
    # is checked against finite differences above
    rng = np.random.default_rng(10 + seed)
    cam = make_camera(skew=0.5 * seed)
    T, X = random_scene(rng, 60)
    proj = cam.project(X, T, jacobian=True)
    g = rng.normal(size=(len(X), 2))
    np.testing.assert_allclose(proj.pullback(g), np.einsum("ni,nij->nj", g, proj.jacobian), rtol=1e-12, atol=1e-9)
    for i in range(0, len(X), 7):
        uv, depth, J = cam.project_point(X[i], T, jacobian=True)
        np.testing.assert_allclose(uv, proj.uv[i], rtol=1e-12, atol=1e-9)
        assert depth == pytest.approx(proj.depth[i], rel=1e-12)
        np.testing.assert_allclose(J, proj.jacobian[i], rtol=1e-10, atol=1e-9)
    assert cam.project_point(X[0], T)[2] is None


def test_scaled_camera_keeps_rays():
    cam = make_camera()
    half = cam.scaled(0.5)
    assert (half.width, half.height) == (320, 180)
    rng = np.random.default_rng(3)
    T, X = random_scene(rng, 50)
    a, b = cam.project(X, T).uv, half.project(X, T).uv
    np.testing.assert_allclose((a + 0.5) * 0.5 - 0.5, b, atol=1e-9)


def test_bad_intrinsics_rejected():
    with pytest.raises(ValueError, match="intrinsics"):
        PinholeCamera(np.eye(2), 640, 360)
    with pytest.raises(ValueError, match="size"):
        PinholeCamera(np.eye(3), 0, 360)
