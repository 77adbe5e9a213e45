"""Backbone: a torchvision EfficientNet trunk with a ``FeaturePyramidNetwork`` on top.

The trunk is ``torchvision.models.efficientnet_bX(weights=None).features[:8]`` (the final 1×1
expansion conv ``features[8]`` and the classifier are dropped). Stage outputs are taken at
strides 4, 8, 16, 32 (after ``features[2]``, ``[3]``, ``[5]``, ``[7]``) and fed to the FPN, whose
levels are named ``"0"`` … ``"3"`` (strides 4 … 32), as torchvision's detection models expect.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import torch
import torchvision
from torch import Tensor, nn
from torchvision.ops import FeaturePyramidNetwork

from ..errors import InputError

#: indices into ``efficientnet.features`` whose outputs are returned, and their strides.
STAGE_INDICES = (2, 3, 5, 7)
STRIDES = (4, 8, 16, 32)
LEVEL_NAMES = ("0", "1", "2", "3")


def load_local_weights(model: nn.Module, path: str | Path) -> None:
    """Load a LOCAL torchvision classification state_dict (.pth) into ``model`` (features only).

    Keys ``features.*`` must all be present with matching shapes; ``classifier.*`` is ignored.
    A dict with a ``"state_dict"``/``"model"`` entry is unwrapped.

    Raises:
        InputError: naming ``path``, when it is missing, unreadable, or does not match the model.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "backbone weights file not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means "not a state_dict"
        raise InputError(path, f"cannot read backbone weights ({type(e).__name__}: {e})") from e
    if isinstance(state, dict):
        for key in ("state_dict", "model"):
            if key in state and isinstance(state[key], dict):
                state = state[key]
    if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
        raise InputError(path, "backbone weights are not a state_dict of tensors")
    own = {k: v for k, v in model.state_dict().items() if k.startswith("features.")}
    given = {k: v for k, v in state.items() if k.startswith("features.")}
    missing = sorted(set(own) - set(given))
    unexpected = sorted(set(given) - set(own))
    wrong = sorted(k for k in set(own) & set(given) if own[k].shape != given[k].shape)
    if missing or unexpected or wrong:
        parts = []
        for label, keys in (("missing", missing), ("unexpected", unexpected), ("shape mismatch", wrong)):
            if keys:
                parts.append(f"{label} {len(keys)} key(s), e.g. {keys[:3]}")
        raise InputError(path, "backbone weights do not match the model: " + "; ".join(parts))
    model.load_state_dict(given, strict=False)


class EfficientNetTrunk(nn.Module):
    """EfficientNet stages returning multi-scale features.

    Args:
        name: torchvision builder name, ``efficientnet_b0`` … ``efficientnet_b7``.
        weights: optional local state_dict path (see :func:`load_local_weights`).
        stochastic_depth: torchvision's ``stochastic_depth_prob`` (training only).
    """

    def __init__(self, name: str, weights: str | Path | None = None, stochastic_depth: float = 0.2):
        super().__init__()
        builder = getattr(torchvision.models, name, None)
        if builder is None or not name.startswith("efficientnet_b"):
            raise ValueError(f"backbone {name!r} is not a torchvision efficientnet_b0..b7")
        net = builder(weights=None, stochastic_depth_prob=stochastic_depth)
        if weights is not None:
            load_local_weights(net, weights)
        self.body = net.features[: STAGE_INDICES[-1] + 1]
        self.out_channels = [self._stage_channels(self.body[i]) for i in STAGE_INDICES]

    @staticmethod
    def _stage_channels(stage: nn.Module) -> int:
        convs = [m for m in stage.modules() if isinstance(m, nn.Conv2d)]
        return convs[-1].out_channels

    def forward(self, x: Tensor) -> "OrderedDict[str, Tensor]":
        """Args: x (B,3,H,W) normalised image. Returns ``{"0".."3": (B,C_i,≈H/s_i,≈W/s_i)}``,
        s = 4, 8, 16, 32."""
        out: OrderedDict[str, Tensor] = OrderedDict()
        for i, block in enumerate(self.body):
            x = block(x)
            if i in STAGE_INDICES:
                out[LEVEL_NAMES[STAGE_INDICES.index(i)]] = x
        return out


class BackboneWithFPN(nn.Module):
    """EfficientNet trunk + ``torchvision.ops.FeaturePyramidNetwork``.

    Args:
        name: EfficientNet variant.
        fpn_channels: FPN output channels (all levels).
        weights: optional local state_dict path for the trunk.
        stochastic_depth: torchvision's ``stochastic_depth_prob`` of the trunk (training only).
    """

    def __init__(self, name: str, fpn_channels: int, weights: str | Path | None = None,
                 stochastic_depth: float = 0.2):
        super().__init__()
        self.trunk = EfficientNetTrunk(name, weights, stochastic_depth)
        self.fpn = FeaturePyramidNetwork(self.trunk.out_channels, fpn_channels)
        self.out_channels = fpn_channels

    def forward(self, x: Tensor) -> "OrderedDict[str, Tensor]":
        """Args: x (B,3,H,W) normalised image. Returns ``{"0".."3": (B,fpn_channels,H/s,W/s)}``
        for strides s = 4, 8, 16, 32."""
        return self.fpn(self.trunk(x))
