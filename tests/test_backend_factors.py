import gtsam
import numpy as np
import pytest

from sparseloc.backend.factors import (
    cauchy_whiten, lane_border_error, lane_border_factor, light_error, light_factor,
)
from gtsam.symbol_shorthand import X
from sparseloc.geometry import PinholeCamera, pose, retract


def smooth_cost(uv):
    """An analytic stand-in for a cost map: value and exact gradient."""
    u, v = uv[:, 0], uv[:, 1]
    c = 5.0 + 3.0 * np.sin(u / 37.0) * np.cos(v / 23.0) + 0.001 * (u - 300) ** 2
    gu = 3.0 / 37.0 * np.cos(u / 37.0) * np.cos(v / 23.0) + 0.002 * (u - 300)
    gv = -3.0 / 23.0 * np.sin(u / 37.0) * np.sin(v / 23.0)
    return c, np.stack([gu, gv], axis=1)


@pytest.fixture
def scene():
    rng = np.random.default_rng(0)
    cam = PinholeCamera.from_fov(640, 360, 70.0)
    T = pose(3.0, -1.0, 0.2, yaw=0.3, pitch=0.01, roll=-0.02)
    local = np.column_stack([rng.uniform(5, 40, 150), rng.uniform(-8, 8, 150), np.zeros(150)])
    pts = np.stack([T.transformFrom(p) for p in local])
    return cam, T, pts


def fd_jacobian(f, T, h=1e-6):
    cols = []
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        cols.append((f(retract(T, d)) - f(retract(T, -d))) / (2 * h))
    return np.stack(cols, axis=-1)


def test_cauchy_whitening_is_the_cauchy_loss():
    r = np.linspace(-10, 10, 101)
    for k in (0.5, 2.0):
        rt, d = cauchy_whiten(r, k)
        np.testing.assert_allclose(0.5 * rt**2, 0.5 * k**2 * np.log1p((r / k) ** 2), rtol=1e-12)
        h = 1e-6
        fd = (cauchy_whiten(r + h, k)[0] - cauchy_whiten(r - h, k)[0]) / (2 * h)
        ok = np.abs(r) > 1e-3
        np.testing.assert_allclose(d[ok], fd[ok], rtol=1e-6)
        assert cauchy_whiten(np.array([0.0]), k)[1][0] == 1.0


def test_lane_border_jacobian_matches_finite_differences(scene):
    cam, T, pts = scene
    r, J = lane_border_error(T, pts, cam, smooth_cost, 20.0, 2.0, 2.0, jacobian=True)
    F = fd_jacobian(lambda X: lane_border_error(X, pts, cam, smooth_cost, 20.0, 2.0, 2.0)[0], T)
    scale = np.abs(J).max(axis=1, keepdims=True) + 1e-9
    assert np.all(np.abs(J - F) <= 1e-5 * scale + 1e-9)


def test_points_behind_the_camera_cost_the_cap(scene):
    cam, T, pts = scene
    behind = np.stack([T.transformFrom(np.array([-5.0, 0.0, 0.0]))])
    r, J = lane_border_error(T, behind, cam, smooth_cost, 20.0, 2.0, 2.0, jacobian=True)
    assert r[0] == pytest.approx(cauchy_whiten(np.array([10.0]), 2.0)[0][0])
    np.testing.assert_array_equal(J, 0.0)


def cost_map_scene(seed: int = 0):
    """A real cost map (a smooth random field with ridges, padded to its cap) and border
    points in front of, behind, and beside a camera, some projecting off the image."""
    from sparseloc.costmap import costmap_from_array

    rng = np.random.default_rng(seed)
    cam = PinholeCamera(np.array([[470.0, 0.4, 318.7], [0.0, 465.0, 181.2], [0.0, 0.0, 1.0]]), 640, 360)
    yy, xx = np.mgrid[0:180, 0:320]
    img = 12.0 + 8.0 * np.sin(xx / 9.0 + rng.uniform(0, 6)) * np.cos(yy / 7.0) + rng.normal(0, 0.3, xx.shape)
    cm = costmap_from_array(np.clip(img, 0.0, 20.0), cap=20.0)
    # a half-resolution map of the 640x360 image: rebuild it at that grid (scale 0.5)
    from sparseloc.costmap import CostMap

    cm = CostMap(cm.grid, cm.pad, 640, 360, cm.cap, cm.border_grid)
    T = pose(3.0, -1.0, 0.2, yaw=0.3, pitch=0.01, roll=-0.02)
    local = np.column_stack([rng.uniform(-6, 45, 400), rng.uniform(-25, 25, 400), rng.uniform(-1.6, 0.5, 400)])
    return cam, cm, T, np.stack([T.transformFrom(p) for p in local])


@pytest.mark.parametrize("seed", range(3))
def test_compiled_lane_residuals_match_the_numpy_path(seed):
    # the compiled loop (a CostMap) and the numpy reference (its .sample) give the same residuals
    # and Jacobian for points in the image, off it, in the padding ramp and behind the camera
    cam, cm, T, pts = cost_map_scene(seed)
    depth = cam.project(pts, T).depth
    assert (depth < 1.0).sum() > 20 and (~cam.project(pts, T).valid & (depth > 1.0)).sum() > 20
    for weight, sigma, k in ((1.0, 2.0, 3.0), (0.3, 8.0, 1.0)):
        r, J = lane_border_error(T, pts, cam, cm, 17.0, sigma, k, jacobian=True, weight=weight)
        r_np, J_np = lane_border_error(T, pts, cam, cm.sample, 17.0, sigma, k, jacobian=True, weight=weight)
        np.testing.assert_allclose(r, r_np, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(J, J_np, rtol=1e-9, atol=1e-9 * np.abs(J_np).max())
        assert lane_border_error(T, pts, cam, cm, 17.0, sigma, k, weight=weight)[1] is None


def test_compiled_lane_jacobian_matches_finite_differences():
    cam, cm, T, pts = cost_map_scene(5)
    r, J = lane_border_error(T, pts, cam, cm, 20.0, 2.0, 3.0, jacobian=True)
    F = fd_jacobian(lambda X: lane_border_error(X, pts, cam, cm, 20.0, 2.0, 3.0)[0], T, h=1e-7)
    assert (np.abs(J).max(axis=1) > 0).sum() > 100         # most points see a slope
    scale = np.abs(J).max(axis=1, keepdims=True) + 1e-6
    assert np.all(np.abs(J - F) <= 1e-6 * scale), np.abs(J - F).max()


def test_custom_factor_matches_its_function(scene):
    cam, T, pts = scene
    f = lane_border_factor(1, pts, cam, smooth_cost, 20.0, 2.0, 2.0)
    v = gtsam.Values()
    v.insert(1, T)
    r, J = lane_border_error(T, pts, cam, smooth_cost, 20.0, 2.0, 2.0, jacobian=True)
    assert f.error(v) == pytest.approx(0.5 * np.sum(r**2))
    lin = f.linearize(v)
    A, b = lin.jacobian()
    np.testing.assert_allclose(A, J, atol=1e-9)
    np.testing.assert_allclose(b, -r, atol=1e-9)


def test_light_jacobian_matches_finite_differences(scene):
    cam, T, _ = scene
    c = T.transformFrom(np.array([30.0, 2.0, 4.0]))
    z = np.array([320.0, 100.0])
    e, J = light_error(T, c, z, cam, jacobian=True)
    F = fd_jacobian(lambda X: light_error(X, c, z, cam)[0], T)
    np.testing.assert_allclose(J, F, rtol=1e-6, atol=1e-6 * np.abs(J).max())
    f = light_factor(1, c, z, np.array([4.0, 9.0]), cam, k=3.0)
    v = gtsam.Values()
    v.insert(1, T)
    w = e / np.sqrt([4.0, 9.0])
    # GTSAM's robust error: the Cauchy loss of the whitened norm
    assert f.error(v) == pytest.approx(0.5 * 9.0 * np.log1p(np.sum(w**2) / 9.0), rel=1e-9)


def test_wheel_odometry_jacobians_match_finite_differences():
    from sparseloc.backend.factors import wheel_odometry_error

    rng = np.random.default_rng(3)
    for _ in range(5):
        A = pose(*rng.normal(size=3) * 10, yaw=rng.uniform(-3, 3), pitch=0.02, roll=-0.01)
        delta = pose(1.1, 0.05, 0.01, yaw=0.03, pitch=0.002).matrix()
        B = retract(A.compose(gtsam.Pose3(delta)), rng.normal(size=6) * 0.01)
        s, b, dt = 1.02, 0.004, 0.2
        err = lambda X, Y, s_, b_: wheel_odometry_error(X, Y, delta, s_, b_, dt)[0]  # noqa: E731
        e, (Hp, Hn, Hs, Hb) = wheel_odometry_error(A, B, delta, s, b, dt, jacobian=True)
        Fp = fd_jacobian(lambda X: err(X, B, s, b), A)
        Fn = fd_jacobian(lambda X: err(A, X, s, b), B)
        h = 1e-6
        Fs = (err(A, B, s + h, b) - err(A, B, s - h, b)) / (2 * h)
        Fb = (err(A, B, s, b + h) - err(A, B, s, b - h)) / (2 * h)
        np.testing.assert_allclose(Hp, Fp, atol=1e-6)
        np.testing.assert_allclose(Hn, Fn, atol=1e-6)
        np.testing.assert_allclose(Hs[:, 0], Fs, atol=1e-6)
        np.testing.assert_allclose(Hb[:, 0], Fb, atol=1e-6)
        # odometry that read 2 % long and turned 0.004 rad/s too far left, over 0.2 s: zero error
        # at that scale and bias; the true step's yaw is the measured one minus b·dt
        R_true = gtsam.Rot3(delta[:3, :3]).compose(gtsam.Rot3.Rz(-b * dt))
        B0 = A.compose(gtsam.Pose3(R_true, s * delta[:3, 3]))
        np.testing.assert_allclose(err(A, B0, s, b), 0, atol=1e-9)
        assert np.linalg.norm(err(A, B0, s, 0.0)) == pytest.approx(b * dt, rel=1e-6)


def test_wheel_odometry_factor_linearizes_with_its_optional_keys():
    from sparseloc.backend.factors import wheel_odometry_error, wheel_odometry_factor

    A, B = pose(0, 0, 0), pose(1.0, 0.1, 0.0, yaw=0.05)
    delta = pose(1.05, 0.08, 0.0, yaw=0.06).matrix()
    sig = np.array([0.01, 0.01, 0.02, 0.05, 0.05, 0.01])
    v = gtsam.Values()
    v.insert(X(0), A)
    v.insert(X(1), B)
    v.insert(gtsam.symbol("s", 0), 0.97)
    v.insert(gtsam.symbol("b", 0), 0.01)
    for ks, kb, s, b in ((None, None, 1.0, 0.0), (gtsam.symbol("s", 0), None, 0.97, 0.0),
                         (None, gtsam.symbol("b", 0), 1.0, 0.01),
                         (gtsam.symbol("s", 0), gtsam.symbol("b", 0), 0.97, 0.01)):
        f = wheel_odometry_factor(X(0), X(1), delta, sig, key_scale=ks, key_bias=kb, dt=0.5)
        e, H = wheel_odometry_error(A, B, delta, s, b, 0.5, jacobian=True)
        assert f.error(v) == pytest.approx(0.5 * np.sum((e / sig) ** 2), rel=1e-9)
        lin = f.linearize(v)
        Ab, rhs = lin.jacobian()
        want = np.hstack([H[0], H[1]] + ([H[2]] if ks is not None else []) + ([H[3]] if kb is not None else []))
        np.testing.assert_allclose(Ab, want / sig[:, None], atol=1e-9)
        np.testing.assert_allclose(rhs, -e / sig, atol=1e-9)


def test_ground_error_is_height_and_tilt_and_its_jacobian_matches_finite_differences():
    from sparseloc.backend.factors import ground_error, ground_factor

    # a road sloping 4 % up along x with a 1 % cross slope: z = 0.04 x + 0.01 y + 2
    n = np.array([-0.04, -0.01, 1.0]) / np.linalg.norm([-0.04, -0.01, 1.0])
    d = -n @ np.array([0.0, 0.0, 2.0])
    # a vehicle 0.1 m above it, pitched 1° nose-down and rolled 0.5° against the road
    x, y = 5.0, -3.0
    T = pose(x, y, 0.04 * x + 0.01 * y + 2.0 + 0.1 / n[2], yaw=0.0,
             pitch=-np.arctan(0.04) + np.radians(1.0), roll=np.arctan(0.01) + np.radians(0.5))
    e, J = ground_error(T, n, d, jacobian=True)
    assert e[2] == pytest.approx(0.1, abs=1e-9)                       # height along the normal
    assert abs(e[0]) == pytest.approx(np.sin(np.radians(1.0)), rel=0.05)
    assert abs(e[1]) == pytest.approx(np.sin(np.radians(0.5)), rel=0.05)
    level = pose(x, y, 0.04 * x + 0.01 * y + 2.0, yaw=0.0, pitch=-np.arctan(0.04), roll=0.0)
    assert abs(ground_error(level, n, d)[0][0]) < 1e-3                 # pitch follows the slope
    rng = np.random.default_rng(5)
    for _ in range(5):
        X0 = pose(*rng.normal(size=3) * 5, yaw=rng.uniform(-3, 3), pitch=rng.normal() * 0.05,
                  roll=rng.normal() * 0.05)
        e, J = ground_error(X0, n, d, jacobian=True)
        F = fd_jacobian(lambda X: ground_error(X, n, d)[0], X0)
        np.testing.assert_allclose(J, F, atol=1e-7)
    f = ground_factor(1, n, d, np.array([0.01, 0.02, 0.05]))
    v = gtsam.Values()
    v.insert(1, T)
    e, _ = ground_error(T, n, d)
    assert f.error(v) == pytest.approx(0.5 * np.sum((e / [0.01, 0.02, 0.05]) ** 2))


def test_compiled_wheel_odometry_matches_gtsams_arithmetic():
    # the factor's compiled residual and Jacobians against wheel_odometry_error (GTSAM's Pose3
    # between / Logmap / LogmapDerivative / AdjointMap), residual rotations from 1e-9 rad to 2 rad
    from sparseloc.backend.factors import wheel_odometry_error
    from sparseloc.backend.kernels import wheel_odometry_residual

    rng = np.random.default_rng(7)
    e, H = np.empty(6), np.empty((6, 14))
    for _ in range(300):
        A = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3) * 20)
        d = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3) * 0.02), np.array([1.5, 0.01, 0.0]) + rng.normal(size=3) * 0.1)
        w = rng.normal(size=3)
        w *= 10 ** rng.uniform(-9, 0.3) / np.linalg.norm(w)
        s, b, dt = 1 + rng.normal() * 0.02, rng.normal() * 1e-3, 0.2
        M = gtsam.Pose3(d.rotation().compose(gtsam.Rot3.Rz(-b * dt)), s * d.translation())
        B = A.compose(M).compose(gtsam.Pose3(gtsam.Rot3.Expmap(w), rng.normal(size=3) * 0.05))
        e0, H0 = wheel_odometry_error(A, B, d, s, b, dt, jacobian=True)
        assert wheel_odometry_residual(A.matrix(), B.matrix(), d.rotation().matrix(), np.asarray(d.translation()),
                                       s, b, dt, True, e, H)
        np.testing.assert_allclose(e, e0, rtol=0, atol=1e-12)
        np.testing.assert_allclose(H, np.hstack(H0), rtol=0, atol=1e-11)
    # a residual of half a turn is left to GTSAM (False, nothing written)
    A = gtsam.Pose3()
    B = gtsam.Pose3(gtsam.Rot3.Rz(np.pi - 1e-3), np.zeros(3))
    e[:] = 7.0
    assert not wheel_odometry_residual(A.matrix(), B.matrix(), np.eye(3), np.zeros(3), 1.0, 0.0, 0.2, True, e, H)
    assert np.all(e == 7.0)
