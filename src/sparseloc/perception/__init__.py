"""Perception: the output type every stage reads (here), evidential losses (``losses``), calibration
metrics (``calibration``) and the network. Submodules import torch; this package itself does not."""

from .output import ALTERNATIVE, BACKGROUND, DIRECT, NUM_CLASSES, Detections, PerceptionOutput

__all__ = ["ALTERNATIVE", "BACKGROUND", "DIRECT", "NUM_CLASSES", "Detections", "PerceptionOutput"]
