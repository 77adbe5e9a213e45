"""What perception returns for one image: the interface between the network (or the simulator's
oracle) and the cost map / traffic-light matcher. Pure numpy, no torch."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# BDD100K drivable-area classes.
DIRECT, ALTERNATIVE, BACKGROUND = 0, 1, 2
NUM_CLASSES = 3


@dataclass(frozen=True)
class Detections:
    """Traffic-light boxes with evidential (NIG) uncertainty per box edge.

    Attributes:
        boxes: (N,4) mean (x_min, y_min, x_max, y_max) in pixels.
        var_aleatoric: (N,4) aleatoric variance per coordinate (px²), β/(α−1).
        var_epistemic: (N,4) epistemic variance per coordinate (px²), β/(υ(α−1)).
        scores: (N,) detection confidence in [0, 1].
    """

    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    var_aleatoric: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    var_epistemic: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        n = len(np.asarray(self.boxes).reshape(-1, 4))
        for name in ("boxes", "var_aleatoric", "var_epistemic"):
            a = np.asarray(getattr(self, name), dtype=float).reshape(-1, 4)
            if len(a) != n:
                raise ValueError(f"detections: {name} has {len(a)} rows, boxes have {n}")
            object.__setattr__(self, name, a)
        s = np.asarray(self.scores, dtype=float).reshape(-1)
        if len(s) != n:
            raise ValueError(f"detections: scores has {len(s)} entries, boxes have {n}")
        object.__setattr__(self, "scores", s)

    def __len__(self) -> int:
        return len(self.boxes)

    @property
    def centers(self) -> np.ndarray:
        """(N,2) box centres (u, v)."""
        return 0.5 * (self.boxes[:, :2] + self.boxes[:, 2:])

    @property
    def variance(self) -> np.ndarray:
        """(N,4) total predictive variance per coordinate (aleatoric + epistemic)."""
        return self.var_aleatoric + self.var_epistemic


@dataclass(frozen=True)
class PerceptionOutput:
    """Perception of one image.

    Attributes:
        probs: (K,H,W) float32 expected class probabilities (Dirichlet mean α/S), K = 3:
            direct drivable, alternative drivable, background.
        uncertainty: (H,W) float32 u = K/S in (0, 1].
        detections: traffic lights.
    """

    probs: np.ndarray
    uncertainty: np.ndarray
    detections: Detections = field(default_factory=Detections)

    def __post_init__(self) -> None:
        p = np.asarray(self.probs, dtype=np.float32)
        u = np.asarray(self.uncertainty, dtype=np.float32)
        if p.ndim != 3 or p.shape[0] != NUM_CLASSES:
            raise ValueError(f"perception: probs must be ({NUM_CLASSES},H,W), got {p.shape}")
        if u.shape != p.shape[1:]:
            raise ValueError(f"perception: uncertainty {u.shape} does not match probs {p.shape[1:]}")
        object.__setattr__(self, "probs", p)
        object.__setattr__(self, "uncertainty", u)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the image it describes."""
        return self.probs.shape[2], self.probs.shape[1]

    @property
    def labels(self) -> np.ndarray:
        """(H,W) arg-max class."""
        return np.argmax(self.probs, axis=0).astype(np.uint8)
