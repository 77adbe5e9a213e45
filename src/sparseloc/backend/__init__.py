"""Back end: factors, the sliding-window localizer and the single-frame localizer."""

from .localizer import (
    ADDITIONS,
    BACKENDS,
    DEFAULT_PRIOR_SIGMA,
    Localizer,
    LocalizerConfig,
    PoseEstimate,
    localize_single_frame,
)

__all__ = ["ADDITIONS", "BACKENDS", "DEFAULT_PRIOR_SIGMA", "Localizer", "LocalizerConfig", "PoseEstimate", "localize_single_frame"]
