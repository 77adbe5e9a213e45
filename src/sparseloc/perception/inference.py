"""Run a trained perception network on camera images (PAPER §1): :class:`Perception`.

Images of any size are resized to the preset's input size (bilinear, as in training); the
outputs are mapped back to the camera image: Dirichlet probabilities and uncertainty resized
bilinearly (a convex combination per pixel, so probabilities still sum to 1 and u stays in
(0, 1]), boxes scaled by (w/W, h/H) and box variances by the square of that factor.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..errors import InputError
from .config import PerceptionConfig
from .data import resize_image, to_tensor
from .model import EvidentialMultiTaskNet
from .output import Detections, PerceptionOutput
from .train import _load_checkpoint_dict, config_from_dict


class Perception:
    """A trained :class:`EvidentialMultiTaskNet` in eval mode.

    Args:
        model: the network (put in eval mode, moved to ``device``).
        device: torch device.
        batch_size: images per forward pass in :meth:`predict`.
    """

    def __init__(self, model: EvidentialMultiTaskNet, device: str | torch.device = "cpu", batch_size: int = 4):
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.cfg: PerceptionConfig = model.cfg
        self.input_hw = (self.cfg.input.height, self.cfg.input.width)
        self.batch_size = max(1, int(batch_size))
        self.semantic_classes: list[str] = ["direct", "alternative", "background"]
        self.epoch: int | None = None

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device = "cpu", batch_size: int = 4) -> "Perception":
        """Load ``checkpoint.pt`` written by :func:`sparseloc.perception.train.train`.

        Raises:
            InputError: naming the file when it is missing, unreadable, not a sparseloc
                checkpoint, or its weights do not fit the architecture in its config.
        """
        state = _load_checkpoint_dict(path, map_location="cpu")
        try:
            cfg = config_from_dict(state["config"])
        except (TypeError, ValueError, KeyError, InputError) as e:
            raise InputError(path, f"checkpoint holds an invalid perception config: {e}") from None
        model = EvidentialMultiTaskNet(cfg)
        try:
            model.load_state_dict(state["model"])
        except (RuntimeError, KeyError, TypeError) as e:
            first = str(e).strip().splitlines()
            raise InputError(path, "weights do not match the architecture of the checkpoint's config"
                                   + (f" ({first[0][:200]} ...)" if first else "")) from None
        p = cls(model, device, batch_size)
        p.semantic_classes = list(state.get("semantic_classes", p.semantic_classes))
        p.epoch = int(state["epoch"])
        return p

    # ------------------------------------------------------------------ input
    def _prepare(self, images) -> list[Tensor]:
        """→ list of ((3,H,W) float tensor in [0, 1] at the input size, original (h, w))."""
        if isinstance(images, Tensor):
            if images.ndim != 4 or images.shape[1] != 3:
                raise ValueError(f"perception: a tensor batch must be (B,3,H,W), got {tuple(images.shape)}")
            if images.shape[0] == 0 or images.shape[2] < 2 or images.shape[3] < 2:
                raise ValueError(f"perception: empty image batch {tuple(images.shape)}")
            if images.dtype == torch.uint8:
                x = images.float() / 255.0
            elif images.is_floating_point():
                x = images.float()
                if not bool(torch.isfinite(x).all()):
                    raise ValueError("perception: the image tensor holds NaN or infinite values")
                if float(x.min()) < 0.0 or float(x.max()) > 1.0:
                    raise ValueError("perception: a float image tensor must be in [0, 1]")
            else:
                raise ValueError(f"perception: image tensor dtype {images.dtype} (need uint8 or float)")
            x = x.cpu()
            h, w = x.shape[-2:]
            if (h, w) != self.input_hw:
                x = F.interpolate(x, size=self.input_hw, mode="bilinear", align_corners=False).clamp_(0, 1)
            return [(xi, (int(h), int(w))) for xi in x]
        if isinstance(images, np.ndarray):
            raise ValueError("perception: pass a list of (H,W,3) uint8 images or a (B,3,H,W) tensor, "
                             f"not one array of shape {images.shape}")
        if not isinstance(images, Sequence):
            raise ValueError(f"perception: images must be a list of arrays or a tensor, got {type(images).__name__}")
        out = []
        for i, img in enumerate(images):
            if not isinstance(img, np.ndarray):
                raise ValueError(f"perception: image {i} is a {type(img).__name__}, not a numpy array")
            if img.ndim != 3 or img.shape[2] != 3:
                raise ValueError(f"perception: image {i} must be (H,W,3) RGB, got shape {img.shape}")
            if img.dtype != np.uint8:
                raise ValueError(f"perception: image {i} must be uint8, got {img.dtype}")
            if img.shape[0] < 2 or img.shape[1] < 2:
                raise ValueError(f"perception: image {i} is too small ({img.shape[1]}x{img.shape[0]})")
            out.append((to_tensor(resize_image(img, self.input_hw)), (img.shape[0], img.shape[1])))
        return out

    # ------------------------------------------------------------------ predict
    @torch.no_grad()
    def predict(self, images) -> list[PerceptionOutput]:
        """Perception of each image at its own size.

        Args:
            images: list of (H,W,3) uint8 RGB arrays (sizes may differ), or a (B,3,H,W) tensor
                (uint8, or float in [0, 1]).
        Returns: one :class:`PerceptionOutput` per image.
        Raises:
            ValueError: naming the image and the problem (not an image, wrong dtype/shape, NaN).
        """
        frames = self._prepare(images)
        H, W = self.input_hw
        outputs: list[PerceptionOutput] = []
        for start in range(0, len(frames), self.batch_size):
            chunk = frames[start:start + self.batch_size]
            sizes = [hw for _, hw in chunk]
            batch = torch.stack([x for x, _ in chunk]).to(self.device)
            results = self.model(batch)
            for res, (h, w) in zip(results, sizes):
                outputs.append(self._to_output(res, h, w, H, W))
        return outputs

    def _to_output(self, res: dict[str, Tensor], h: int, w: int, H: int, W: int) -> PerceptionOutput:
        if "evidence" in res:
            alpha = res["evidence"].float() + 1.0
            s = alpha.sum(dim=0, keepdim=True)
            probs = alpha / s
            unc = alpha.shape[0] / s
        else:
            probs = torch.softmax(res["logits"].float(), dim=0)
            unc = 1.0 - probs.max(dim=0, keepdim=True).values
        maps = torch.cat([probs, unc], dim=0)[None]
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
