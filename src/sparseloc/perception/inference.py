"""Run a trained perception network on camera images (Petek et al. 2022, §1): :class:`Perception`.

Images of any size are resized to the preset's input size (bilinear, as in training); the
outputs are mapped back to the camera image: Dirichlet probabilities and uncertainty resized
bilinearly (a convex combination per pixel, so probabilities still sum to 1 and u stays in
(0, 1]), boxes scaled by (w/W, h/H) and box variances by the square of that factor.

Bad input raises :class:`ImageError` (an :class:`~sparseloc.errors.InputError`) naming the image
(its file, or its index in the call) and what is wrong; a bad checkpoint raises
:class:`~sparseloc.errors.InputError` naming the file.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..datasets.bdd100k import decode_image
from ..errors import InputError
from .config import PerceptionConfig, config_from_dict
from .data import resize_image, to_tensor
from .model import EvidentialMultiTaskNet, semantic_maps
from ..observation import Detections, PerceptionOutput
from .optimize import for_inference
from .recalibration import Recalibration
from .checkpoint import CHECKPOINT_NAME, load_checkpoint_dict


class ImageError(InputError, ValueError):
    """An image given to :meth:`Perception.predict` that cannot be used. ``source`` is the file
    or ``"image <i>"`` (its index in the call). Also a ``ValueError``, as before."""


class Perception:
    """A trained :class:`EvidentialMultiTaskNet` in eval mode.

    Args:
        model: the network (put in eval mode, moved to ``device``).
        device: torch device.
        batch_size: images per forward pass in :meth:`predict`.
        optimize: run a copy with BatchNorm folded into the convolutions and, on CPU, channels-last
            memory (:func:`~sparseloc.perception.optimize.for_inference`: the same function, about
            twice as fast on CPU); ``False`` runs ``model`` itself.
    """

    def __init__(self, model: EvidentialMultiTaskNet, device: str | torch.device = "cpu", batch_size: int = 4,
                 optimize: bool = True):
        self.device = torch.device(device)
        self.model = for_inference(model, self.device) if optimize else model.to(self.device).eval()
        self._memory_format = (torch.channels_last if optimize and self.device.type == "cpu"
                               else torch.contiguous_format)
        self.cfg: PerceptionConfig = model.cfg
        self.input_hw = (self.cfg.input.height, self.cfg.input.width)
        self.batch_size = max(1, int(batch_size))
        self.semantic_classes: list[str] = ["direct", "alternative", "background"]
        self.epoch: int | None = None

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device = "cpu", batch_size: int = 4,
                        optimize: bool = True) -> "Perception":
        """Load ``checkpoint.pt`` written by :func:`sparseloc.perception.train.train`.

        The backbone's initial weights named in the checkpoint's config are not read (the
        checkpoint holds all weights), so a checkpoint moves between machines on its own.

        Raises:
            InputError: naming the file when it is missing, a folder, unreadable, not a sparseloc
                checkpoint, or its weights do not fit the architecture in its config.
        """
        path = Path(path)
        if path.is_dir():
            hint = (f"; did you mean {path / CHECKPOINT_NAME}?" if (path / CHECKPOINT_NAME).is_file()
                    else "")
            raise InputError(path, f"is a folder, not a checkpoint file{hint}")
        return cls.from_state(load_checkpoint_dict(path, map_location="cpu"), path, device, batch_size, optimize)

    @classmethod
    def from_state(cls, state: dict, path: str | Path, device: str | torch.device = "cpu",
                   batch_size: int = 4, optimize: bool = True) -> "Perception":
        """The same from a checkpoint already read (``path`` names it in errors)."""
        try:
            cfg = config_from_dict(state["config"])
        except (TypeError, ValueError, KeyError, AttributeError, InputError) as e:
            raise InputError(path, f"checkpoint holds an invalid perception config: {e}") from None
        cfg = dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, weights=None))
        model = EvidentialMultiTaskNet(cfg)
        weights = state["model"]
        problem = _state_dict_mismatch(model.state_dict(), weights)
        if problem:
            raise InputError(path, f"weights do not fit the architecture of its config ({_describe(cfg)}): "
                                   f"{problem}; was it written with another preset or edited?")
        model.load_state_dict(weights)
        try:
            model.recalibration = Recalibration.from_dict(state.get("recalibration"))
        except (TypeError, ValueError, AttributeError) as e:
            raise InputError(path, f"checkpoint holds an invalid recalibration: {e}") from None
        p = cls(model, device, batch_size, optimize)
        p.semantic_classes = list(state.get("semantic_classes", p.semantic_classes))
        try:
            p.epoch = int(state["epoch"])
        except (TypeError, ValueError):
            raise InputError(path, f"checkpoint epoch {state['epoch']!r} is not a number") from None
        return p

    # ------------------------------------------------------------------ input
    def _prepare(self, images, expected_hw: tuple[int, int] | None) -> list[tuple[Tensor, tuple[int, int]]]:
        """→ list of ((3,H,W) float tensor in [0, 1] at the input size, original (h, w))."""
        if isinstance(images, Tensor):
            return self._prepare_tensor(images, expected_hw)
        if isinstance(images, (np.ndarray, str, Path)):
            raise ImageError(None, "perception: pass a list of images ((H,W,3) uint8 RGB arrays or "
                                   "image files) or a (B,3,H,W) tensor, not one "
                                   + (f"array of shape {images.shape}" if isinstance(images, np.ndarray)
                                      else f"path ({images}): wrap it in a list"))
        if not isinstance(images, Sequence):
            raise ImageError(None, "perception: images must be a list of arrays or image files, or a "
                                   f"tensor; got {type(images).__name__}")
        out = []
        for i, item in enumerate(images):
            img, source = self._load(i, item, len(images))
            if expected_hw is not None and img.shape[:2] != expected_hw:
                raise ImageError(source, f"is {_wxh(img.shape[:2])} (width x height), the camera is "
                                         f"declared {_wxh(expected_hw)}")
            out.append((to_tensor(resize_image(img, self.input_hw)), (img.shape[0], img.shape[1])))
        return out

    @staticmethod
    def _load(i: int, item, n: int = 2) -> tuple[np.ndarray, str | Path]:
        """Entry ``i`` of a list of ``n`` → ((H,W,3) uint8 RGB, what to name it in errors)."""
        if isinstance(item, (str, Path)):
            try:
                img = decode_image(Path(item), cv2.IMREAD_COLOR)
            except InputError as e:   # the file names it; its place matters in a longer list
                raise ImageError(e.source, e.problem + (f" (image {i})" if n > 1 else "")) from None
            return cv2.cvtColor(img, cv2.COLOR_BGR2RGB), item
        source = f"image {i}"
        if not isinstance(item, np.ndarray):
            raise ImageError(source, f"is a {type(item).__name__}, not an (H,W,3) uint8 RGB array "
                                     "or an image file path")
        if item.ndim == 2 or (item.ndim == 3 and item.shape[2] != 3):
            n = 1 if item.ndim == 2 else item.shape[2]
            raise ImageError(source, f"has {n} channel(s) (shape {item.shape}); need (H,W,3) RGB")
        if item.ndim != 3:
            raise ImageError(source, f"must be (H,W,3) RGB, got shape {item.shape}")
        if item.dtype != np.uint8:
            nan = np.issubdtype(item.dtype, np.floating) and not bool(np.isfinite(item).all())
            raise ImageError(source, f"has dtype {item.dtype}{' with NaN/inf values' if nan else ''}; "
                                     "need uint8 RGB in 0..255")
        if item.shape[0] < 2 or item.shape[1] < 2:
            raise ImageError(source, f"is too small ({_wxh(item.shape[:2])})")
        return item, source

    def _prepare_tensor(self, images: Tensor, expected_hw: tuple[int, int] | None):
        src = "image tensor"
        if images.ndim != 4 or images.shape[1] != 3:
            raise ImageError(src, f"a tensor batch must be (B,3,H,W), got {tuple(images.shape)}")
        if images.shape[0] == 0 or images.shape[2] < 2 or images.shape[3] < 2:
            raise ImageError(src, f"empty image batch {tuple(images.shape)}")
        h, w = int(images.shape[2]), int(images.shape[3])
        if expected_hw is not None and (h, w) != expected_hw:
            raise ImageError(src, f"images are {_wxh((h, w))} (width x height), the camera is "
                                  f"declared {_wxh(expected_hw)}")
        if images.dtype == torch.uint8:
            x = images.float() / 255.0
        elif images.is_floating_point():
            x = images.float()
            bad = (~torch.isfinite(x)).flatten(1).any(dim=1)
            if bool(bad.any()):
                raise ImageError(src, f"image(s) {_indices(bad)} hold NaN or infinite values")
            bad = ((x < 0) | (x > 1)).flatten(1).any(dim=1)
            if bool(bad.any()):
                raise ImageError(src, f"image(s) {_indices(bad)} have values outside [0, 1] "
                                      "(a float tensor must be in [0, 1]; uint8 in 0..255)")
        else:
            raise ImageError(src, f"dtype {images.dtype}; need uint8 or float in [0, 1]")
        x = x.cpu()
        if (h, w) != self.input_hw:
            x = F.interpolate(x, size=self.input_hw, mode="bilinear", align_corners=False).clamp_(0, 1)
        return [(xi, (h, w)) for xi in x]

    # ------------------------------------------------------------------ predict
    @torch.no_grad()
    def predict(self, images, expected_hw: tuple[int, int] | None = None) -> list[PerceptionOutput]:
        """Perception of each image at its own size.

        Args:
            images: list of (H,W,3) uint8 RGB arrays and/or image file paths (read with OpenCV;
                sizes may differ), or a (B,3,H,W) tensor (uint8, or float in [0, 1]).
            expected_hw: (height, width) the caller's camera calibration declares; an image of
                another size is an error instead of being resized silently.
        Returns: one :class:`PerceptionOutput` per image.
        Raises:
            ImageError: an ``InputError`` (and ``ValueError``) naming the image (file or index)
                and the problem: unreadable file, not an image, wrong dtype / channels / size,
                NaN.
        """
        if expected_hw is not None:
            if len(expected_hw) != 2 or min(int(v) for v in expected_hw) < 1:
                raise ValueError(f"perception: expected_hw must be (height, width) > 0, got {expected_hw!r}")
            expected_hw = (int(expected_hw[0]), int(expected_hw[1]))
        frames = self._prepare(images, expected_hw)
        H, W = self.input_hw
        outputs: list[PerceptionOutput] = []
        for start in range(0, len(frames), self.batch_size):
            chunk = frames[start:start + self.batch_size]
            sizes = [hw for _, hw in chunk]
            batch = torch.stack([x for x, _ in chunk]).to(self.device).contiguous(memory_format=self._memory_format)
            results = self.model(batch)
            for res, (h, w) in zip(results, sizes):
                outputs.append(self._to_output(res, h, w, H, W))
        return outputs

    def _to_output(self, res: dict[str, Tensor], h: int, w: int, H: int, W: int) -> PerceptionOutput:
        probs, unc = semantic_maps(res)
        maps = torch.cat([probs, unc[None]], dim=0)[None]
        if (h, w) != (H, W):
            maps = F.interpolate(maps, size=(h, w), mode="bilinear", align_corners=False)
        maps = maps[0].cpu()
        probs = maps[:-1]
        probs = probs / probs.sum(dim=0, keepdim=True)
        unc = maps[-1].clamp(min=float(np.finfo(np.float32).tiny), max=1.0)
        sx, sy = w / W, h / H
        scale = np.array([sx, sy, sx, sy])
        det = Detections(
            boxes=res["boxes"].float().cpu().numpy().astype(np.float64) * scale,
            var_aleatoric=res["var_aleatoric"].float().cpu().numpy().astype(np.float64) * scale**2,
            var_epistemic=res["var_epistemic"].float().cpu().numpy().astype(np.float64) * scale**2,
            scores=res["scores"].float().cpu().numpy().astype(np.float64),
        )
        return PerceptionOutput(probs.numpy(), unc.numpy(), det)


# --------------------------------------------------------------------------- helpers


def _wxh(hw: tuple[int, int]) -> str:
    return f"{hw[1]}x{hw[0]}"


def _indices(mask: Tensor) -> str:
    idx = torch.nonzero(mask).flatten().tolist()
    return ", ".join(str(i) for i in idx[:8]) + (" ..." if len(idx) > 8 else "")


def _describe(cfg: PerceptionConfig) -> str:
    return (f"preset {cfg.name!r}: {cfg.backbone.name}, {cfg.fpn.channels} FPN channels, "
            f"input {cfg.input.width}x{cfg.input.height}")


def _state_dict_mismatch(own: Mapping[str, Tensor], given) -> str:
    """'' when ``given`` is a state dict that loads into a model with state ``own``, else what differs."""
    if not isinstance(given, Mapping) or not all(isinstance(v, Tensor) for v in given.values()):
        return "the 'model' entry is not a state dict of tensors"
    missing = [k for k in own if k not in given]
    unexpected = [k for k in given if k not in own]
    wrong = [k for k in own if k in given and tuple(own[k].shape) != tuple(given[k].shape)]
    parts = []
    if wrong:
        k = wrong[0]
        parts.append(f"{len(wrong)} tensor(s) of another shape, e.g. {k} is {tuple(given[k].shape)} "
                     f"in the checkpoint, {tuple(own[k].shape)} in the network")
    for label, keys in (("missing", missing), ("unexpected", unexpected)):
        if keys:
            parts.append(f"{len(keys)} {label}, e.g. {keys[0]}")
    return "; ".join(parts)
