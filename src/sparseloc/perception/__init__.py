"""Perception: the evidential multi-task network (``model``), its losses, training, inference,
calibration metrics and recalibration. What it returns for an image is
:class:`sparseloc.observation.PerceptionOutput`, on the ground floor, so that the stages that read
it do not depend on this package. Submodules import torch; this package itself does not."""

from pathlib import Path

#: The checkpoint that ships with the package (``sparseloc calibration`` uses it by default).
DEFAULT_CHECKPOINT = Path(__file__).parent / "weights" / "cpu.pt"

__all__ = ["DEFAULT_CHECKPOINT"]
