import cv2
import numpy as np

from sparseloc.observation import BACKGROUND, DIRECT
from sparseloc.sim.oracle import OracleConfig, oracle_detections, oracle_perception


def road_label(h=180, w=320):
    lab = np.full((h, w), BACKGROUND, np.uint8)
    pts = np.array([[100, h - 1], [150, 80], [170, 80], [300, h - 1]], np.int32)
    cv2.fillConvexPoly(lab, pts, 1)
    cv2.fillConvexPoly(lab, np.array([[100, h - 1], [150, 80], [160, 80], [200, h - 1]], np.int32), DIRECT)
    return lab


def test_probabilities_and_uncertainty_follow_the_label():
    lab = road_label()
    out = oracle_perception(lab, np.zeros((0, 4)), np.zeros(0), seed=0,
                            cfg=OracleConfig(warp_px=0.0, dropout_blobs=0))
    np.testing.assert_allclose(out.probs.sum(axis=0), 1.0, atol=1e-5)
    edge = cv2.Canny(lab * 100, 1, 1) > 0
    far = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 3) > 6
    assert np.mean(out.labels[far] == lab[far]) > 0.999
    assert out.uncertainty[edge].mean() > 5 * out.uncertainty[far].mean()
    # uncertainty is K/S: consistent with the probabilities' Dirichlet strength
    assert np.all((out.uncertainty > 0) & (out.uncertainty <= 1))


def test_warp_moves_borders_a_little_and_is_seeded():
    lab = road_label()
    a = oracle_perception(lab, np.zeros((0, 4)), np.zeros(0), seed=1)
    b = oracle_perception(lab, np.zeros((0, 4)), np.zeros(0), seed=1)
    c = oracle_perception(lab, np.zeros((0, 4)), np.zeros(0), seed=2)
    np.testing.assert_array_equal(a.probs, b.probs)
    assert not np.array_equal(a.probs, c.probs)
    assert 0.0 < np.mean(a.labels != lab) < 0.05


def test_box_variances_are_calibrated():
    rng = np.random.default_rng(0)
    gt = np.array([[300.0, 50.0, 312.0, 80.0]])
    z = []
    for _ in range(3000):
        det = oracle_detections(gt, np.zeros(1), (640, 360), rng, OracleConfig(false_positive_rate=0))
        if len(det):
            z.append((det.boxes[0] - gt[0]) / np.sqrt(det.variance[0]))
    z = np.array(z)
    assert 0.85 < len(z) / 3000 < 1.0           # some misses
    np.testing.assert_allclose(z.std(axis=0), 1.0, atol=0.06)   # z-scores: unit variance
    np.testing.assert_allclose(z.mean(axis=0), 0.0, atol=0.06)


def test_occluded_and_tiny_lights_are_missed_more():
    rng = np.random.default_rng(1)
    cfg = OracleConfig(false_positive_rate=0)
    def rate(box, occ):
        return np.mean([len(oracle_detections(np.array([box]), np.array([occ]), (640, 360), rng, cfg))
                        for _ in range(500)])
    big = [300.0, 50.0, 312.0, 80.0]
    assert rate(big, 0.0) > rate(big, 0.6) + 0.3
    assert rate([300.0, 50.0, 301.0, 52.0], 0.0) == 0.0
