"""Perception: the output type every stage reads (here), evidential losses (``losses``), calibration
metrics (``calibration``) and the network. Submodules import torch; this package itself does not."""

from pathlib import Path

from .output import ALTERNATIVE, BACKGROUND, DIRECT, NUM_CLASSES, Detections, PerceptionOutput

#: The checkpoint that ships with the package (``sparseloc calibration`` uses it by default).
DEFAULT_CHECKPOINT = Path(__file__).parent / "weights" / "cpu.pt"

__all__ = ["ALTERNATIVE", "BACKGROUND", "DEFAULT_CHECKPOINT", "DIRECT", "NUM_CLASSES", "Detections",
           "PerceptionOutput"]
