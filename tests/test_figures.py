"""The qualitative figures: inputs in, PNGs out, and the small helpers behind them."""

from __future__ import annotations

import numpy as np

from sparseloc.experiments.figures import (FramePanel, border_fragments, edge_widths, plot_reprojection,
                                          plot_softmax_vs_evidential, tint)
from sparseloc.geometry import PinholeCamera
from sparseloc.maps import MapIndex
from sparseloc.observation import Detections, PerceptionOutput

from conftest import build_fixture_map


def _perception(h=90, w=160, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.dirichlet(np.ones(3), size=(h, w)).transpose(2, 0, 1).astype(np.float32)
    det = Detections(boxes=[[10, 10, 20, 30]], var_aleatoric=[[1, 4, 9, 16]], var_epistemic=[[0, 0, 0, 0]], scores=[0.9])
    return PerceptionOutput(p, rng.uniform(0.1, 1, (h, w)), det)


def test_tint_is_the_image_where_there_is_no_road():
    img = np.full((90, 160, 3), 200, np.uint8)
    per = _perception()
    per.probs[:] = 0
    per.probs[2] = 1
    assert np.allclose(tint(img, per), 200 / 255)


def test_edge_widths_are_the_std_clipped():
    assert np.allclose(edge_widths([[1, 4, 9, 100]]), [[1, 2, 3, 6]])
    assert np.allclose(edge_widths([[0, -1, 0.01, 0]]), 0.6)


def test_border_fragments_counts_pieces():
    b = np.zeros((20, 20), bool)
    b[2, 2:10] = True
    b[10:15, 15] = True
    assert border_fragments(b) == 2


def test_figures_write_pngs(tmp_path):
    hd = build_fixture_map()
    index = MapIndex(hd)
    cam = PinholeCamera.from_fov(160, 90, 70.0)
    per = _perception()
    img = np.full((90, 160, 3), 120, np.uint8)
    T = np.eye(4)
    plot_reprojection(tmp_path / "r.png", [FramePanel(img, per, T, "a"), FramePanel(img, per, T, "b")], index, cam)
    plot_softmax_vs_evidential(tmp_path / "s.png", [img], [per], [_perception(seed=1)])
    for name in ("r.png", "s.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"
