"""Oracle perception: a :class:`PerceptionOutput` made from the simulator's ground truth, degraded
the way a real evidential network errs, so that the back end can be built and measured before
the network exists (and stays as the "perfect perception" ablation).

Semantics. Evidence for the true class is high far from class borders and falls to almost
nothing on them, so the Dirichlet uncertainty u = K/S peaks on the borders as it does for the
network; the label is first warped by a smooth random displacement (borders off by a pixel or
two), blurred, and some blobs lose evidence (shadows, glare). Painted lines and kerbs inside
the drivable area (between two lanes of the same class, where the label has no edge) also get
little evidence: an evidential network trained on drivable-area labels is unsure there too, and
that is what the D+ cost map finds and the arg-max baseline D cannot.

Boxes. Visible lights are detected with a probability that falls with occlusion and size; box
edges get Gaussian noise whose variance is what the detector reports (aleatoric), plus a smaller
epistemic share; a few false detections appear per hundred frames.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..datasets import Sequence
from ..errors import InputError
from ..maps import MapIndex
from ..observation import NUM_CLASSES, Detections, PerceptionOutput

GROUNDTRUTH = "groundtruth"   # the folder of a simulated drive with its labels (drivable/, lights.json)


@dataclass(frozen=True)
class OracleConfig:
    """Degradation knobs (pixels refer to the label image)."""

    max_evidence: float = 60.0      # evidence of the true class far from borders
    min_evidence: float = 0.3
    border_sigma: float = 2.5       # px: how fast evidence recovers away from a border
    blur_sigma: float = 1.2         # px: soft class transitions
    warp_px: float = 1.0            # px: amplitude of the smooth border displacement
    dropout_blobs: float = 1.5      # mean number of low-evidence blobs per frame
    detect_prob: float = 0.95
    min_box_height: float = 4.0     # px: smaller lights are missed
    box_sigma: tuple[float, float] = (0.7, 0.04)   # px: σ = a + b · box height
    epistemic_share: float = 0.25
    false_positive_rate: float = 0.03   # per frame


def _smooth_field(shape, amp: float, scale: float, rng: np.random.Generator) -> np.ndarray:
    h, w = shape
    gh, gw = max(2, int(h / scale) + 2), max(2, int(w / scale) + 2)
    coarse = rng.normal(size=(gh, gw)).astype(np.float32)
    return cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC) * amp


def marking_mask(index, camera, T_world_vehicle, drivable: np.ndarray, max_range: float = 60.0) -> np.ndarray:
    """(H,W) bool: visible map lane borders drawn into the image (1 px lines), kept only where
    the label shows drivable area next to them (objects hide the ground there otherwise)."""
    h, w = drivable.shape
    mask = np.zeros((h, w), np.uint8)
    T_wc = camera.T_world_camera(T_world_vehicle)
    idx = index.near(T_wc[:2, 3], max_range)
    if len(idx):
        idx = np.sort(idx)
        p = camera.project(index.points[idx], T_world_vehicle, margin=-50.0, min_depth=1.0)
        same = (np.diff(index.point_border[idx]) == 0) & (np.diff(idx) == 1)
        ok = same & p.valid[:-1] & p.valid[1:]
        a = np.round(p.uv[:-1][ok] * 16).astype(np.int32)   # 4 bits of sub-pixel precision
        b = np.round(p.uv[1:][ok] * 16).astype(np.int32)
        if len(a):
            segs = [seg.reshape(-1, 1, 2) for seg in np.stack([a, b], axis=1)]
            cv2.polylines(mask, segs, False, 255, 1, cv2.LINE_AA, 4)
    road = cv2.dilate((drivable != 2).astype(np.uint8), np.ones((3, 3), np.uint8))
    return (mask > 96) & (road > 0)


def oracle_semantics(drivable: np.ndarray, rng: np.random.Generator,
                     cfg: OracleConfig = OracleConfig(), markings: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Evidential probabilities (K,H,W) and uncertainty (H,W) from a label image (H,W) in {0,1,2}.

    ``markings`` (H,W) bool: painted lines inside the drivable area (see :func:`marking_mask`).
    """
    lab = np.asarray(drivable, dtype=np.uint8)
    if lab.ndim != 2:
        raise ValueError(f"drivable label must be (H,W), got {lab.shape}")
    h, w = lab.shape
    if cfg.warp_px > 0:
        dx = _smooth_field((h, w), cfg.warp_px, 60.0, rng)
        dy = _smooth_field((h, w), cfg.warp_px, 60.0, rng)
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        lab = cv2.remap(lab, gx + dx, gy + dy, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    # both pixels of every label change: the low-evidence band is centred on the true edge
    # (marking one side only shifts every border by half a pixel, which is a longitudinal
    # bias of decimetres at 30 m)
    edge = np.zeros((h, w), dtype=bool)
    dh = lab[:, 1:] != lab[:, :-1]
    dv = lab[1:, :] != lab[:-1, :]
    edge[:, 1:] |= dh
    edge[:, :-1] |= dh
    edge[1:, :] |= dv
    edge[:-1, :] |= dv
    if markings is not None:
        m = np.asarray(markings, dtype=np.uint8)
        if cfg.warp_px > 0:
            m = cv2.remap(m, gx + dx, gy + dy, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
        edge |= m > 0
    dist = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 3)
    strength = cfg.min_evidence + cfg.max_evidence * (1.0 - np.exp(-(dist / cfg.border_sigma) ** 2))
    for _ in range(rng.poisson(cfg.dropout_blobs)):
        cx, cy = rng.uniform(0, w), rng.uniform(h * 0.4, h)
        r = rng.uniform(10, 45)
        yy, xx = np.ogrid[:h, :w]
        blob = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * r * r))
        strength = strength * (1.0 - 0.9 * blob)
    onehot = np.stack([(lab == k).astype(np.float32) for k in range(NUM_CLASSES)])
    if cfg.blur_sigma > 0:
        onehot = np.stack([cv2.GaussianBlur(c, (0, 0), cfg.blur_sigma) for c in onehot])
    alpha = 1.0 + strength[None] * onehot
    S = alpha.sum(axis=0)
    return (alpha / S).astype(np.float32), (NUM_CLASSES / S).astype(np.float32)


def oracle_detections(boxes: np.ndarray, occluded: np.ndarray, image_size: tuple[int, int],
                      rng: np.random.Generator, cfg: OracleConfig = OracleConfig()) -> Detections:
    """Noisy detections with variances from ground-truth boxes (N,4) and occlusion (N,)."""
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
    occluded = np.asarray(occluded, dtype=float).reshape(-1)
    w, h = image_size
    out_b, out_a, out_e, out_s = [], [], [], []
    for b, occ in zip(boxes, occluded):
        bh = b[3] - b[1]
        if bh < cfg.min_box_height:
            continue
        p = cfg.detect_prob * (1.0 - occ) * min(1.0, bh / (2.5 * cfg.min_box_height))
        if rng.random() >= p:
            continue
        sigma = cfg.box_sigma[0] + cfg.box_sigma[1] * bh
        out_b.append(b + rng.normal(size=4) * sigma)
        var = np.full(4, sigma**2)
        out_a.append(var * (1 - cfg.epistemic_share))
        out_e.append(var * cfg.epistemic_share)
        out_s.append(float(rng.uniform(0.7, 0.99)))
    for _ in range(rng.poisson(cfg.false_positive_rate)):
        bw = rng.uniform(4, 14)
        x0, y0 = rng.uniform(0, w - bw), rng.uniform(0, h * 0.45)
        out_b.append(np.array([x0, y0, x0 + bw, y0 + 2.6 * bw]))
        var = np.full(4, (0.3 * bw) ** 2)
        out_a.append(var * 0.5)
        out_e.append(var * 0.5)
        out_s.append(float(rng.uniform(0.5, 0.7)))
    if not out_b:
        return Detections()
    return Detections(np.array(out_b), np.array(out_a), np.array(out_e), np.array(out_s))


def oracle_perception(drivable: np.ndarray, boxes: np.ndarray, occluded: np.ndarray,
                      seed: int, cfg: OracleConfig = OracleConfig(),
                      markings: np.ndarray | None = None) -> PerceptionOutput:
    """Perception of one frame from its ground truth; deterministic for ``seed``."""
    rng = np.random.default_rng(seed)
    probs, u = oracle_semantics(drivable, rng, cfg, markings)
    h, w = u.shape
    return PerceptionOutput(probs, u, oracle_detections(boxes, occluded, (w, h), rng, cfg))


class OraclePerception:
    """Perception from the simulator's ground truth of a sequence (``DIR/groundtruth``): the
    drivable labels and light boxes, plus the map's lane borders drawn with the true pose."""

    def __init__(self, seq: Sequence, index: MapIndex, seed: int = 0):
        self.root = Path(seq.root)
        self.seq = seq
        self.index = index
        gt = self.root / GROUNDTRUTH
        if not (gt / "lights.json").is_file() or not (gt / "drivable").is_dir():
            raise InputError(gt, "no simulator ground truth here: --oracle needs a simulated drive "
                                 "(sparseloc simulate drive); use --checkpoint for real data")
        self.lights = json.loads((gt / "lights.json").read_text())
        self.seed = seed

    def __call__(self, k: int, image_path: Path) -> PerceptionOutput:
        lab_path = self.root / GROUNDTRUTH / "drivable" / f"{k:06d}.png"
        lab = cv2.imread(str(lab_path), cv2.IMREAD_UNCHANGED)
        if lab is None:
            raise InputError(lab_path, "missing or unreadable ground-truth label")
        ls = self.lights[k]["lights"] if k < len(self.lights) else []
        boxes = np.array([x["box"] for x in ls], dtype=float).reshape(-1, 4)
        occ = np.array([x["occluded"] for x in ls], dtype=float)
        marks = marking_mask(self.index, self.seq.camera, self.seq.T_world_vehicle[k], lab)
        return oracle_perception(lab, boxes, occ, seed=int(self.seed * 1_000_003 + k), markings=marks)
