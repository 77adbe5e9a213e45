"""Perception: evidential multi-task network (arrives with its issue) and its output type."""

from .output import ALTERNATIVE, BACKGROUND, DIRECT, NUM_CLASSES, Detections, PerceptionOutput

__all__ = ["ALTERNATIVE", "BACKGROUND", "DIRECT", "NUM_CLASSES", "Detections", "PerceptionOutput"]
