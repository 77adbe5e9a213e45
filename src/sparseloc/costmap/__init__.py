"""Differentiable lane-border cost maps: the uncertainty map "D+" (Petek et al. 2022, §3) and the arg-max
baseline "D", bicubic with analytic gradients. Pure numpy + OpenCV."""

from .bicubic import keys_weights, pad_to_constant, sample_bicubic
from .borders import argmax_labels, label_borders, otsu_uint8, uncertainty_borders
from .costmap import (COMBINE_MODES, KINDS, CostMap, CostMapConfig, build_costmap, costmap_d,
                      costmap_dplus, costmap_from_array)

__all__ = ["COMBINE_MODES", "KINDS", "CostMap", "CostMapConfig", "argmax_labels", "build_costmap",
           "costmap_d", "costmap_dplus", "costmap_from_array", "keys_weights", "label_borders",
           "otsu_uint8", "pad_to_constant", "sample_bicubic", "uncertainty_borders"]
