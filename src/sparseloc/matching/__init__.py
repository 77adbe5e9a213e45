"""Traffic-light map matching: map lights ↔ detected boxes, tracked until the light is passed."""

from .lights import (
    LightAssociation,
    LightMatcher,
    LightTrack,
    MatcherConfig,
    association_gates,
    box_center_variance,
    gated_assignment,
    pairwise_distances,
    predict_track,
    track_costs,
    usable_detections,
)

__all__ = [
    "LightAssociation", "LightMatcher", "LightTrack", "MatcherConfig", "association_gates",
    "box_center_variance", "gated_assignment", "pairwise_distances", "predict_track", "track_costs",
    "usable_detections",
]
