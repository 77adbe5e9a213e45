"""Constants of the renderer, instance codes, and what a frame returns (labels, JPEG)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

LIGHT_COLORS = ("R", "Y", "G")
# Instance codes of :attr:`RenderedFrame.instance`: kind · INSTANCE_STRIDE + index.
KIND_BOX, KIND_TREE, KIND_LIGHT, KIND_MOVER = 0, 1, 2, 3
INSTANCE_STRIDE = 1 << 24

NEAR = 0.05            # m: near plane for objects (camera z)
GROUND_NEAR = 0.3      # m: near plane for road outlines (ground closer than this is never seen)
MAX_GROUND = 1500.0    # m: rays meeting the ground farther than this see the horizon haze
LIGHT_RANGE = 80.0     # m: lights farther than this get no label
MIN_LIGHT_PX = 3.0     # px: lights whose box is lower than this get no label
MAX_OCCLUDED = 0.9

SHIFT = 3             # fixed-point bits of cv2 drawing coordinates
ONE = float(1 << SHIFT)
FACES = np.array([[0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7], [4, 5, 6, 7]])


def instance_code(kind: int, index: int) -> int:
    """Code of object ``index`` of ``kind`` (KIND_BOX: world.boxes, KIND_TREE: world.trees,
    KIND_LIGHT: traffic-light id, KIND_MOVER: the frame's movers)."""
    return int(kind) * INSTANCE_STRIDE + int(index)


def decode_instance(code: int) -> tuple[int, int]:
    """(kind, index) of an instance code (code ≥ 0)."""
    return int(code) // INSTANCE_STRIDE, int(code) % INSTANCE_STRIDE




@dataclass(frozen=True)
class LightLabel:
    """One traffic light in a frame.

    Attributes:
        light_id: id of the map's traffic light.
        box: (4,) x1, y1, x2, y2 (px) of the housing's front face, clipped to the image.
        occluded: fraction of the (in-image) front face hidden by nearer objects or terrain.
        truncated: the face is cut by the image border.
        color: lit lamp, ``R``, ``Y`` or ``G``.
    """

    light_id: int
    box: np.ndarray
    occluded: float
    truncated: bool
    color: str


@dataclass(frozen=True)
class RenderedFrame:
    """A rendered camera frame.

    Attributes:
        image: (H,W,3) uint8 RGB after exposure, blur and noise (before JPEG).
        drivable: (H,W) uint8 BDD100K drivable area: 0 direct, 1 alternative, 2 background.
        lights: labels of the visible traffic lights, by increasing id.
        instance: (H,W) int32 code of the object seen in each pixel (:func:`decode_instance`),
            -1 for ground and sky.
    """

    image: np.ndarray
    drivable: np.ndarray
    lights: list[LightLabel]
    instance: np.ndarray | None = None


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    """JPEG bytes of an (H,W,3) uint8 RGB image."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"encode_jpeg: expected an (H,W,3) uint8 RGB image, got {img.dtype} {img.shape}")
    if not 1 <= int(quality) <= 100:
        raise ValueError(f"encode_jpeg: quality must be in 1..100, got {quality}")
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("encode_jpeg: OpenCV could not encode the image")
    return buf.tobytes()


@dataclass
class Frame:
    """Per-frame camera quantities and light."""

    R: np.ndarray        # (3,3) R_world_camera
    c: np.ndarray        # (3,) camera centre (world)
    sun: np.ndarray
    amb: float
    direct: float
    norm: float

    def to_cam(self, P: np.ndarray) -> np.ndarray:
        """World points (...,3) → camera frame."""
        return (P - self.c) @ self.R

    def shade(self, n: np.ndarray) -> np.ndarray:
        """(...,) light factor of surfaces with world normals n (...,3)."""
        return (self.amb + self.direct * np.maximum(n @ self.sun, 0.0)) / self.norm


LAMP_LIT = {"R": np.array([255.0, 62.0, 40.0]) * 1.35, "Y": np.array([255.0, 196.0, 40.0]) * 1.3,
             "G": np.array([60.0, 255.0, 150.0]) * 1.3}
LAMP_OFF = {"R": np.array([58.0, 22.0, 20.0]), "Y": np.array([56.0, 48.0, 18.0]),
             "G": np.array([16.0, 46.0, 32.0])}
TRUNK = np.array([92.0, 70.0, 52.0])
LOW = 4              # px: ground rays are solved on a grid this much coarser, then upsampled
MARCH_FROM = 30.0    # m: coarse rays meeting the tangent plane farther than this are marched
MARCH_STEPS = 22     # geometric samples from 1 m to MAX_GROUND
DETAIL_M = 0.025     # m: texel of the near-field grain
DETAIL_PX = 512      # px: its period
GRAIN = 0.07         # its amplitude (relative brightness, one sigma)
LANE_RANGE = 500.0   # m: road lanelets farther than this are not labelled
