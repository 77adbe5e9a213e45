"""An eval-mode network made faster without changing what it computes: BatchNorm folded into the
convolution before it, weights and activations in channels-last memory.

In eval mode a BatchNorm after a convolution is an affine map per channel, so it folds into the
convolution's weight and bias (``torch.nn.utils.fusion.fuse_conv_bn_eval``); what remains of a
timm ``BatchNormAct2d`` (its dropout and activation) stays in its place. Channels-last lets
oneDNN run the depthwise and 1×1 convolutions of the EfficientNet trunks without reordering each
tensor. Measured on the shipped ``cpu`` network, two threads: the whole pass 246 → 130 ms
(docs/perception.md, "Inference").
"""

from __future__ import annotations

import copy

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

__all__ = ["fold_batchnorm", "for_inference"]


def fold_batchnorm(module: nn.Module) -> int:
    """Fold every BatchNorm that directly follows a convolution among a module's children, in place.

    A pair is a ``nn.Conv2d`` child immediately followed (in registration order, which is the
    order of execution in torchvision's ``Conv2dNormActivation`` and ``FeaturePyramidNetwork``
    and in timm's EfficientNet blocks) by a ``nn.BatchNorm2d`` child in eval mode. The BatchNorm is
    replaced by ``nn.Identity`` (or by the dropout and activation of a timm ``BatchNormAct2d``).

    Returns: the number of BatchNorms folded.
    Raises:
        ValueError: the module is in training mode (batch statistics cannot be folded).
    """
    if any(m.training for m in module.modules()):
        raise ValueError("fold_batchnorm: the module is in training mode; call .eval() first")
    return _fold(module)


def _fold(module: nn.Module) -> int:
    folded = 0
    names = list(module._modules)
    for a, b in zip(names, names[1:]):
        conv, bn = module._modules[a], module._modules[b]
        if type(conv) is nn.Conv2d and isinstance(bn, nn.BatchNorm2d) and bn.track_running_stats:
            module._modules[a] = fuse_conv_bn_eval(conv, bn)
            rest = [bn._modules[k] for k in ("drop", "act") if bn._modules.get(k) is not None]
            module._modules[b] = (nn.Sequential(*rest) if rest else nn.Identity()).eval()
            folded += 1
    for child in module.children():
        folded += _fold(child)
    return folded


def for_inference(model: nn.Module, device: torch.device) -> nn.Module:
    """A copy of ``model`` for inference on ``device``: eval mode, BatchNorm folded; channels-last
    on CPU. The argument is left as it was."""
    fast = copy.deepcopy(model).to(device).eval()
    fold_batchnorm(fast)
    if device.type == "cpu":
        fast = fast.to(memory_format=torch.channels_last)
    return fast
