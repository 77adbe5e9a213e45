"""Cost maps D and D+: bicubic sampling against a slow reference, continuity off-image, borders on
oracle perception, Otsu against an independent implementation, edge cases."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from sparseloc.costmap import (COMBINE_MODES, CostMapConfig, build_costmap, costmap_d,
                               costmap_dplus, costmap_from_array, otsu_uint8, uncertainty_borders)
from sparseloc.costmap.borders import uncertainty_to_uint8
from sparseloc.observation import ALTERNATIVE, BACKGROUND, DIRECT, PerceptionOutput
from sparseloc.sim.oracle import OracleConfig, oracle_perception

H, W = 180, 320
CLEAN = OracleConfig(warp_px=0.0, dropout_blobs=0.0)


def road_label(h: int = H, w: int = W) -> np.ndarray:
    """Two lanes (direct on the left, alternative on the right) narrowing to a horizon."""
    lab = np.full((h, w), BACKGROUND, np.uint8)
    top = int(0.35 * h)
    cv2.fillPoly(lab, [np.array([[int(0.05 * w), h - 1], [int(0.45 * w), top],
                                 [int(0.55 * w), top], [int(0.97 * w), h - 1]], np.int32)],
                 ALTERNATIVE)
    cv2.fillPoly(lab, [np.array([[int(0.05 * w), h - 1], [int(0.45 * w), top],
                                 [int(0.49 * w), top], [int(0.5 * w), h - 1]], np.int32)], DIRECT)
    return lab


def perceive(lab: np.ndarray, seed: int = 0,
             cfg: OracleConfig = OracleConfig()) -> PerceptionOutput:
    return oracle_perception(lab, np.zeros((0, 4)), np.zeros(0), seed=seed, cfg=cfg)


def edge_pairs(lab: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel points (M,2) half-way between 4-neighbours of different label, and the (H,W)
    mask of both pixels of every such pair."""
    pts, mask = [], np.zeros(lab.shape, bool)
    v, u = np.nonzero(lab[:, 1:] != lab[:, :-1])
    pts.append(np.stack([u + 0.5, v], axis=1))
    mask[v, u] = mask[v, u + 1] = True
    v, u = np.nonzero(lab[1:, :] != lab[:-1, :])
    pts.append(np.stack([u, v + 0.5], axis=1))
    mask[v, u] = mask[v + 1, u] = True
    return np.concatenate(pts).astype(float), mask


def keys_kernel(t: float, a: float = -0.5) -> float:
    """Keys (1981) cubic convolution kernel, straight from its piecewise definition."""
    t = abs(t)
    if t <= 1:
        return (a + 2) * t**3 - (a + 3) * t**2 + 1
    if t < 2:
        return a * t**3 - 5 * a * t**2 + 8 * a * t - 4 * a
    return 0.0


def bicubic_reference(img: np.ndarray, x: float, y: float) -> float:
    """Slow per-point bicubic of img[y, x] (all 16 taps must be inside)."""
    x0, y0 = math.floor(x), math.floor(y)
    total = 0.0
    for j in range(y0 - 1, y0 + 3):
        for i in range(x0 - 1, x0 + 3):
            total += keys_kernel(x - i) * keys_kernel(y - j) * float(img[j, i])
    return total


@pytest.fixture(scope="module")
def frame() -> tuple[np.ndarray, PerceptionOutput]:
    lab = road_label()
    return lab, perceive(lab, seed=3)


@pytest.fixture(scope="module")
def clean_frame() -> tuple[np.ndarray, PerceptionOutput]:
    lab = road_label()
    return lab, perceive(lab, seed=3, cfg=CLEAN)


def smooth_random(rng: np.random.Generator, h: int = 40, w: int = 60) -> np.ndarray:
    return cv2.GaussianBlur(rng.uniform(0, 20, (h, w)).astype(np.float32), (0, 0), 1.5)


# --------------------------------------------------------------------------- 1. sampling


def test_sample_interpolates_at_integer_pixels(frame):
    rng = np.random.default_rng(0)
    img = smooth_random(rng)
    m = costmap_from_array(img, cap=20.0)
    np.testing.assert_array_equal(m.dense(), img.astype(float))
    for kind in ("d", "d+"):
        m = build_costmap(frame[1], kind, CostMapConfig(scale=1.0))   # full resolution: grid = pixels
        np.testing.assert_array_equal(m.dense(), m.cost_grid.astype(float))


def test_sample_matches_slow_keys_reference():
    rng = np.random.default_rng(1)
    img = smooth_random(rng) + rng.normal(0, 0.5, (40, 60)).astype(np.float32)
    m = costmap_from_array(img, cap=20.0)
    uv = rng.uniform([1.0, 1.0], [60 - 3.0, 40 - 3.0], size=(300, 2))
    cost, _ = m.sample(uv)
    ref = np.array([bicubic_reference(img, u, v) for u, v in uv])
    np.testing.assert_allclose(cost, ref, atol=1e-5)


@pytest.mark.parametrize("scale", [0.5, 0.37])
def test_scaled_map_samples_grid_at_scaled_pixel_centres(frame, scale):
    m = costmap_dplus(frame[1], CostMapConfig(scale=scale))
    ws, hs = round(W * scale), round(H * scale)
    assert m.grid_size == (ws, hs)
    rng = np.random.default_rng(2)
    uv = rng.uniform([6.0, 6.0], [W - 8.0, H - 8.0], size=(200, 2))
    cost, _ = m.sample(uv)
    xy = (uv + 0.5) * [ws / W, hs / H] - 0.5    # full-res pixel centres -> grid pixel centres
    ref = np.array([bicubic_reference(m.cost_grid, x, y) for x, y in xy])
    np.testing.assert_allclose(cost, np.maximum(ref, 0.0), atol=1e-5)   # sample clamps at 0


@pytest.mark.parametrize("kind,scale", [("d", 1.0), ("d+", 1.0), ("d+", 0.5)])
def test_gradient_matches_central_differences(frame, kind, scale):
    m = build_costmap(frame[1], kind, CostMapConfig(scale=scale))
    rng = np.random.default_rng(4)
    # inside, across the edges and in the padding
    uv = rng.uniform([-12.0, -12.0], [W + 12.0, H + 12.0], size=(2000, 2))
    _, grad = m.sample(uv)
    h = 1e-5
    fd = np.empty_like(grad)
    for k in range(2):
        step = np.zeros(2)
        step[k] = h
        fd[:, k] = (m.sample(uv + step)[0] - m.sample(uv - step)[0]) / (2 * h)
    assert np.abs(grad).max() > 0.5
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-4 * np.abs(grad).max())


# --------------------------------------------------------------------------- 2. off-image


@pytest.mark.parametrize("kind,scale", [("d", 1.0), ("d+", 1.0), ("d+", 0.5)])
def test_continuous_across_image_border_and_cap_far_outside(frame, kind, scale):
    m = build_costmap(frame[1], kind, CostMapConfig(scale=scale))
    t = np.arange(-60.0, 60.0, 0.01)
    lines = [
        np.stack([t, np.full_like(t, H - 20.0)], axis=1),              # across the left edge
        np.stack([W - 1 + t, np.full_like(t, H - 20.0)], axis=1),      # right edge
        np.stack([np.full_like(t, 0.3 * W), H - 1 + t], axis=1),       # bottom edge, on a lane
        np.stack([np.full_like(t, 0.5 * W), t], axis=1),               # top edge
        np.stack([0.05 * W + t, H - 1 + t], axis=1),                   # bottom-left, diagonal
    ]
    for uv in lines:
        cost, grad = m.sample(uv)
        assert np.all(np.isfinite(cost)) and np.all(cost >= -1e-6)
        assert np.abs(np.diff(cost)).max() < 0.05
        # C1: the gradient is continuous too, except where the clamp at C = 0 acts
        positive = (cost[1:] > 0) & (cost[:-1] > 0)
        assert np.abs(np.diff(grad, axis=0))[positive].max() < 0.05
        assert cost[-1] == m.cap and not grad[-1].any() or cost[0] == m.cap and not grad[0].any()
    far = np.array([[-100.0, 50.0], [W + 100.0, 10.0], [5.0, -1e6], [1e9, 1e9], [W / 2, H + 40]])
    cost, grad = m.sample(far)
    np.testing.assert_array_equal(cost, m.cap)
    np.testing.assert_array_equal(grad, 0.0)


def test_ramp_outside_rises_to_cap():
    m = costmap_from_array(np.zeros((30, 40), np.float32), cap=20.0, outside_ramp=12.0)
    d = np.linspace(0, 30, 301)
    cost, _ = m.sample(np.stack([-d, np.full_like(d, 15.0)], axis=1))
    assert cost[0] == pytest.approx(0.0, abs=1e-9)
    rising = cost < 19.9
    assert np.all(np.diff(cost)[rising[:-1]] >= 0)          # monotone up to cap ...
    assert cost.max() < 20.0 * 1.005                        # ... bicubic overshoots it a hair
    assert cost[d >= 16].min() == pytest.approx(20.0, abs=1e-9)


# --------------------------------------------------------------------------- 3. oracle frames


@pytest.mark.parametrize("combine", COMBINE_MODES)
def test_dplus_is_low_on_true_edges_and_high_far_away(clean_frame, frame, combine):
    cfg = CostMapConfig(combine=combine)
    lab, perception = clean_frame
    m = costmap_dplus(perception, cfg)
    pts, edge = edge_pairs(lab)
    cost, _ = m.sample(pts)
    assert cost.max() < 1.5, cost.max()
    dist = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    far = dist > 25
    assert far.sum() > 1000
    assert m.dense()[far].min() > 0.9 * m.cap
    # perception with displaced borders and low-evidence blobs: still low on the true edges
    cost, _ = costmap_dplus(frame[1], cfg).sample(pts)
    assert np.median(cost) < 1.5 and np.percentile(cost, 90) < 3.0


def test_dplus_border_contains_lane_edges(clean_frame, frame):
    for (lab, perception), grow in ((clean_frame, 3), (frame, 5)):   # frame: borders warped
        m = costmap_dplus(perception)
        _, edge = edge_pairs(lab)
        near = cv2.dilate(m.border.astype(np.uint8), np.ones((grow, grow), np.uint8)).astype(bool)
        assert near[edge].mean() > 0.97
        # and little else: border pixels lie within a few pixels of a true edge
        dist = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        assert np.mean(dist[m.border] <= 3) > 0.95


def test_d_border_is_the_argmax_edges(frame):
    _, perception = frame
    m = costmap_d(perception, CostMapConfig(scale=1.0))   # full resolution: border = pixels
    labels = np.argmax(perception.probs, axis=0)
    _, expected = edge_pairs(labels)
    np.testing.assert_array_equal(m.border, expected)
    # capped distance transform of that border (before the light blur)
    raw = costmap_d(perception, CostMapConfig(scale=1.0, smooth_sigma=0.0))
    ref = np.minimum(cv2.distanceTransform((~expected).astype(np.uint8), cv2.DIST_L2,
                                           cv2.DIST_MASK_PRECISE), 20.0)
    np.testing.assert_allclose(raw.cost_grid, ref, atol=1e-5)


def test_argmax_ties_follow_numpy():
    rng = np.random.default_rng(5)
    p = rng.integers(0, 3, size=(3, 30, 40)).astype(np.float32)      # many ties
    from sparseloc.costmap import argmax_labels
    np.testing.assert_array_equal(argmax_labels(p), np.argmax(p, axis=0))


# --------------------------------------------------------------------------- 4. Otsu


def otsu_reference(img: np.ndarray) -> tuple[int, float]:
    """Threshold t (class 0 = values <= t) maximising between-class variance, and that variance."""
    hist = np.bincount(img.ravel(), minlength=256).astype(float)
    p = hist / hist.sum()
    levels = np.arange(256)
    best_t, best = 0, -1.0
    for t in range(256):
        w0, w1 = p[:t + 1].sum(), p[t + 1:].sum()
        if w0 == 0 or w1 == 0:
            continue
        m0 = (p[:t + 1] * levels[:t + 1]).sum() / w0
        m1 = (p[t + 1:] * levels[t + 1:]).sum() / w1
        var = w0 * w1 * (m0 - m1) ** 2
        if var > best:
            best_t, best = t, var
    return best_t, best


@pytest.mark.parametrize("seed", range(4))
def test_otsu_matches_between_class_variance_maximum(seed):
    rng = np.random.default_rng(seed)
    n = 5000
    a = rng.normal(60 + 10 * seed, 15, n)
    b = rng.normal(170, 25, int(n * (0.2 + 0.15 * seed)))
    img = np.clip(np.concatenate([a, b]), 0, 255).astype(np.uint8).reshape(1, -1)
    t, mask = otsu_uint8(img)
    t_ref, _ = otsu_reference(img)
    # equal up to empty histogram bins between them (same partition of the pixels)
    np.testing.assert_array_equal(mask > 0, img > t_ref)
    assert abs(t - t_ref) <= 2


def test_uncertainty_borders_use_otsu_on_scaled_u(frame):
    _, perception = frame
    u = perception.uncertainty
    u8, lo, hi = uncertainty_to_uint8(u)
    ref8 = np.round((u.astype(float) - u.min()) * 255.0 / (u.max() - u.min()))
    assert np.abs(u8.astype(float) - ref8).max() <= 1
    t_ref, _ = otsu_reference(u8)
    lane = np.ones_like(u)
    border, threshold = uncertainty_borders(u, lane, 0.2)
    np.testing.assert_array_equal(border > 0, u8 > t_ref)
    assert lo < threshold < hi
    # the lane mask removes non-lane pixels
    lane_prob = perception.probs[DIRECT] + perception.probs[ALTERNATIVE]
    border, _ = uncertainty_borders(u, lane_prob, 0.2)
    np.testing.assert_array_equal(border > 0, (u8 > t_ref) & (lane_prob >= 0.2))


# --------------------------------------------------------------------------- 5. edge cases


def background_only(seed: int = 0) -> PerceptionOutput:
    rng = np.random.default_rng(seed)
    p = np.zeros((3, H, W), np.float32)
    p[BACKGROUND] = 0.9
    p[DIRECT] = p[ALTERNATIVE] = 0.05
    u = (0.1 + 0.05 * rng.random((H, W))).astype(np.float32)
    return PerceptionOutput(p, u)


@pytest.mark.parametrize("kind", ["d", "d+"])
@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_empty_frame_is_cap_everywhere(kind, scale):
    for perception in (background_only(), PerceptionOutput(background_only().probs,
                                                           np.full((H, W), 0.3, np.float32))):
        m = build_costmap(perception, kind, CostMapConfig(scale=scale))
        assert not m.border.any() and m.border.shape == (H, W)
        rng = np.random.default_rng(6)
        cost, grad = m.sample(rng.uniform(-30, W + 30, size=(500, 2)))
        np.testing.assert_array_equal(cost, 20.0)
        np.testing.assert_array_equal(grad, 0.0)


@pytest.mark.parametrize("kind,scale", [("d", 1.0), ("d", 0.5), ("d+", 0.5)])
def test_cost_is_never_negative(frame, kind, scale):
    m = build_costmap(frame[1], kind, CostMapConfig(scale=scale, smooth_sigma=0.0))
    rng = np.random.default_rng(8)
    cost, grad = m.sample(rng.uniform([-20, -20], [W + 20, H + 20], size=(100000, 2)))
    assert cost.min() == 0.0                       # Keys undershoots here; clamped
    assert not grad[cost == 0.0].any()


def test_non_finite_points_give_cap_and_zero_gradient(frame):
    m = costmap_dplus(frame[1])
    uv = np.array([[np.nan, 10.0], [10.0, np.inf], [-np.inf, np.nan], [W / 2, H - 5.0]])
    cost, grad = m.sample(uv)
    np.testing.assert_array_equal(cost[:3], m.cap)
    np.testing.assert_array_equal(grad[:3], 0.0)
    assert np.all(np.isfinite(cost)) and np.all(np.isfinite(grad))


def test_unknown_kind_and_combine():
    perception = background_only()
    with pytest.raises(ValueError, match="unknown kind 'dd'"):
        build_costmap(perception, "dd", CostMapConfig())
    with pytest.raises(ValueError, match="combine"):
        CostMapConfig(combine="product")
    with pytest.raises(ValueError, match="scale"):
        CostMapConfig(scale=0.0)
    assert build_costmap(perception, "D+", CostMapConfig()).kind == "d+"


@pytest.mark.parametrize("kind", ["d", "d+"])
@pytest.mark.parametrize("scale", [1.0, 0.5])
@pytest.mark.parametrize("field", ["probs", "uncertainty"])
def test_non_finite_perception_is_rejected(frame, kind, scale, field):
    _, perception = frame
    probs, u = perception.probs.copy(), perception.uncertainty.copy()
    (probs[1] if field == "probs" else u)[17, 33] = np.nan
    bad = PerceptionOutput(probs, u)
    if kind == "d" and field == "uncertainty":      # D does not read the uncertainty
        build_costmap(bad, kind, CostMapConfig(scale=scale))
        return
    with pytest.raises(ValueError, match=f"{field} has 1 non-finite"):
        build_costmap(bad, kind, CostMapConfig(scale=scale))


@pytest.mark.parametrize("kind,combine", [("d", "dist")] + [("d+", c) for c in COMBINE_MODES])
def test_half_scale_agrees_with_full_scale(frame, kind, combine):
    _, perception = frame
    full = build_costmap(perception, kind, CostMapConfig(combine=combine))
    half = build_costmap(perception, kind, CostMapConfig(combine=combine, scale=0.5))
    vv, uu = np.mgrid[0:H, 0:W]
    uv = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(float)
    a, _ = full.sample(uv)
    b, _ = half.sample(uv)
    near = a < full.cap / 2
    diff = np.abs(a - b)[near]
    # the half-resolution border band is one coarse pixel wide: costs near it differ by ~0.5 px
    assert np.percentile(diff, 95) < 1.25 and np.median(diff) < 0.6, (np.percentile(diff, 95),
                                                                       diff.max())


@pytest.mark.parametrize("seed", [1, 4, 7])
def test_half_scale_keeps_thin_ridges_not_blobs(seed):
    """u is max-pooled, not averaged: low-evidence blobs must not become borders at scale 0.5."""
    lab = road_label()
    perception = perceive(lab, seed=seed, cfg=OracleConfig(dropout_blobs=3.0))
    full = costmap_dplus(perception)
    half = costmap_dplus(perception, CostMapConfig(scale=0.5))
    grown = cv2.dilate(full.border.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert np.mean(grown[half.border]) > 0.99


def test_ridges_are_the_white_top_hat_with_a_disc():
    from scipy import ndimage

    from sparseloc.costmap.borders import ridges

    rng = np.random.default_rng(4)
    u = rng.random((40, 60)).astype(np.float32)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7)).astype(bool)
    ref = u - ndimage.grey_opening(u, footprint=disc, mode="nearest")
    assert np.allclose(ridges(u, 7), ref, atol=1e-6)
    assert ridges(u, 2) is u


def test_ridge_borders_drop_plateaus_and_keep_thin_lines():
    """A lane of u = 0.6 (a region the network cannot classify) crossed by a thin line of 0.9:
    Otsu on u takes the whole plateau, Otsu on its ridges only the line."""
    from sparseloc.costmap.borders import uncertainty_borders

    u = np.full((60, 80), 0.05, np.float32)
    u[10:50, 10:70] = 0.6
    u[:, 39:41] = 0.9
    lane = np.ones_like(u)
    plain, _ = uncertainty_borders(u, lane, 0.2)
    thin, _ = uncertainty_borders(u, lane, 0.2, ridge_width=9)
    assert plain[30, 20] == 255 and plain[30, 40] == 255
    assert thin[30, 20] == 0 and thin[30, 40] == 255
    off_line = np.count_nonzero(thin[:, :38]) + np.count_nonzero(thin[:, 42:])
    assert off_line <= 40 < np.count_nonzero(plain[:, :38])    # only the plateau's corners remain
