"""Torch dataset over a BDD100K-layout split (:class:`sparseloc.datasets.bdd100k.Bdd100kSet`) for
training and validating the perception network.

Every sample is brought to the preset's fixed input size (the network does no resizing):

- image: (3,H,W) float32 in [0, 1], RGB, bilinear resize (:func:`resize_image`, the same
  function :mod:`sparseloc.perception.inference` uses);
- ``boxes`` (N,4) float32 x1y1x2y2 in input pixels (scaled with the image), ``labels`` (N,) int64
  all 1 (traffic light), ``drivable`` (H,W) int64 (nearest resize; 0 direct, 1 alternative,
  2 background, 255 = ignored, only where scale jitter pads the border).

Training augmentation (``augment=True``) is deterministic given ``(seed, epoch, index)`` — set the
epoch with :meth:`BddPerceptionDataset.set_epoch` — so it does not depend on worker order:
horizontal flip (p = 0.5; boxes mirrored, classes unchanged), brightness / contrast / per-channel
colour jitter, and a small scale jitter (zoom 0.9–1.15 about a random centre; boxes clipped, those
left with < 40 % of their area or < 2 px dropped; padded mask pixels ignored).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from ..datasets.bdd100k import Bdd100kSet

IGNORE_INDEX = 255
TRAFFIC_LIGHT_LABEL = 1
#: class names of the two heads, stored in checkpoints.
SEMANTIC_CLASSES = ("direct", "alternative", "background")
DETECTION_CLASSES = ("background", "traffic light")


def resize_image(image: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """(h,w,3) uint8 → (H,W,3) uint8, bilinear (``cv2.INTER_LINEAR``); a no-op at the same size."""
    h, w = size_hw
    if image.shape[:2] == (h, w):
        return image
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_LINEAR)


def to_tensor(image: np.ndarray) -> Tensor:
    """(H,W,3) uint8 → (3,H,W) float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255.0)


class BddPerceptionDataset(Dataset):
    """Samples of one BDD100K split at the network input size.

    Args:
        root: BDD100K-layout folder.
        split: ``train`` / ``val``.
        size_hw: network input (H, W), e.g. ``(cfg.input.height, cfg.input.width)``.
        augment: training augmentation (see module doc).
        seed: augmentation seed.
        max_images: use only the first N samples of the split.
    Raises:
        InputError: from :class:`Bdd100kSet` (missing folders, bad labels …) and when loading a
            sample (corrupt image or mask).
    """

    def __init__(self, root: str | Path, split: str, size_hw: tuple[int, int], *,
                 augment: bool = False, seed: int = 0, max_images: int | None = None):
        self.set = Bdd100kSet(root, split)
        self.size_hw = (int(size_hw[0]), int(size_hw[1]))
        self.augment = augment
        self.seed = int(seed)
        self.epoch = 0
        n = len(self.set)
        self.indices = list(range(n if max_images is None else min(n, int(max_images))))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> tuple[Tensor, dict[str, Tensor]]:
        k = self.indices[i]
        image = self.set.load_image(k)
        mask = self.set.load_drivable(k)
        boxes = self.set[k].boxes.astype(np.float64).reshape(-1, 4)
        if self.augment:
            rng = np.random.default_rng([self.seed, self.epoch, k])
            img_f, mask, boxes = _augment(image, mask, boxes, self.size_hw, rng)
            img_t = torch.from_numpy(np.ascontiguousarray(img_f)).permute(2, 0, 1).contiguous()
        else:
            H, W = self.size_hw
            h, w = image.shape[:2]
            img_t = to_tensor(resize_image(image, (H, W)))
            if mask.shape != (H, W):
                mask = cv2.resize(mask, (W, H), interpolation=cv2.INTER_NEAREST)
            boxes = boxes * np.array([W / w, H / h, W / w, H / h])
        target = {
            "boxes": torch.as_tensor(boxes, dtype=torch.float32).reshape(-1, 4),
            "labels": torch.full((len(boxes),), TRAFFIC_LIGHT_LABEL, dtype=torch.int64),
            "drivable": torch.from_numpy(mask.astype(np.int64)),
        }
        return img_t, target


def _augment(image: np.ndarray, mask: np.ndarray, boxes: np.ndarray, size_hw: tuple[int, int],
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flip + scale jitter + resize in one affine warp, then colour jitter.
    Returns image (H,W,3) float32 in [0,1], mask (H,W) uint8, boxes (M,4) in output px."""
    H, W = size_hw
    h, w = image.shape[:2]
    flip = rng.random() < 0.5
    zoom = rng.uniform(0.9, 1.15)
    sx, sy = W / w * zoom, H / h * zoom
    # centre of the output maps to a random point near the image centre
    cx = w / 2 + rng.uniform(-0.5, 0.5) * abs(w - w / zoom)
    cy = h / 2 + rng.uniform(-0.5, 0.5) * abs(h - h / zoom)
    ax = -sx if flip else sx
    M = np.array([[ax, 0.0, W / 2 - ax * cx], [0.0, sy, H / 2 - sy * cy]])
    img = cv2.warpAffine(image, M, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=(0, 0, 0))
    msk = cv2.warpAffine(mask, M, (W, H), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=IGNORE_INDEX)
    if len(boxes):
        xs = boxes[:, [0, 2]] * ax + M[0, 2]
        ys = boxes[:, [1, 3]] * sy + M[1, 2]
        b = np.stack([xs.min(1), ys.min(1), xs.max(1), ys.max(1)], axis=1)
        area = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
        c = np.stack([np.clip(b[:, 0], 0, W), np.clip(b[:, 1], 0, H),
                      np.clip(b[:, 2], 0, W), np.clip(b[:, 3], 0, H)], axis=1)
        carea = (c[:, 2] - c[:, 0]) * (c[:, 3] - c[:, 1])
        keep = (c[:, 2] - c[:, 0] >= 2) & (c[:, 3] - c[:, 1] >= 2) & (carea >= 0.4 * np.maximum(area, 1e-9))
        boxes = c[keep]
    x = img.astype(np.float32) / 255.0
    brightness = rng.uniform(0.75, 1.25)
    contrast = rng.uniform(0.75, 1.25)
    colour = rng.uniform(0.9, 1.1, size=3).astype(np.float32)
    mean = float(x.mean())
    x = (x - mean) * contrast + mean
    x = x * brightness * colour
    return np.clip(x, 0.0, 1.0).astype(np.float32), msk, boxes.reshape(-1, 4)


def collate(batch: list[tuple[Tensor, dict[str, Tensor]]]) -> tuple[Tensor, list[dict[str, Tensor]]]:
    """Images stacked to (B,3,H,W); targets kept as a list of dicts."""
    images = torch.stack([b[0] for b in batch])
    return images, [b[1] for b in batch]
