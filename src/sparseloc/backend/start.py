"""The first pose of a drive: the prior (a GNSS fix) aligned with the first images.

:func:`aligned_start` for a fix known to about a metre (the default start of
:func:`sparseloc.run.localize_sequence`), :func:`searched_start` for a GNSS-grade one metres
and degrees off (``localize --init-sigma``); both search the first few images, each from the
prior carried forward by the odometry, and compare what they found on all of them
(:func:`summed_objective`).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..costmap import build_costmap
from ..datasets.sequence import Odometry, Sequence
from ..maps import MapIndex
from ..observation import PerceptionOutput
from .localizer import LocalizerConfig
from .search import FINE_SIGMA_PX, SearchConfig, candidate_points, global_search, lane_term, objective, occlusion_mask


def first_frames(seq: Sequence, odo: Odometry, step_of: dict, frames: int, first: PerceptionOutput,
                 perceive: Callable[[int], PerceptionOutput | None]):
    """The first ``frames`` frames with perception, as (perception, T_0j (4,4): first frame → frame
    j by the odometry); stops at a frame no odometry step ends at."""
    T_0j = np.eye(4)
    for j in range(min(frames, len(seq))):
        if j > 0:
            i = step_of.get(round(float(seq.timestamps[j]), 6))
            if i is None:
                return
            T_0j = T_0j @ odo.deltas[i]
        p = first if j == 0 else perceive(j)
        if p is not None:
            yield p, T_0j.copy()


def summed_objective(index: MapIndex, seq: Sequence, cfg: LocalizerConfig, T0: np.ndarray,
                     noise_sigma: np.ndarray, candidates: list[np.ndarray],
                     seen: list[tuple[PerceptionOutput, np.ndarray]], lane_weight: float) -> np.ndarray:
    """(C,) each candidate first pose's :func:`~sparseloc.backend.search.objective` (+ the ego-lane
    term times ``lane_weight``) summed over the frames ``seen`` [(perception, T_0j)], each
    candidate carried there by the odometry and compared with the prior ``T0`` carried alike."""
    total = np.zeros(len(candidates))
    C = np.stack(candidates)
    for p, T in seen:
        fine = build_costmap(p, cfg.costmap, cfg.costmap_config)
        Tj = C @ T[None]
        pts = candidate_points(index, seq.camera, T0 @ T, cfg.border_range + 10.0)
        total += np.nan_to_num(objective(pts, Tj, seq.camera, fine, T0 @ T, noise_sigma, cfg, FINE_SIGMA_PX,
                                         road=occlusion_mask(p, cfg), index=index)
                               + lane_term(index, Tj, seq.camera, p, cfg, lane_weight), nan=np.inf, posinf=1e9)
    return total


def aligned_start(index: MapIndex, seq: Sequence, cfg: LocalizerConfig, first: PerceptionOutput, T0: np.ndarray,
                  noise_sigma: np.ndarray, odo: Odometry, step_of: dict, frames: int,
                  perceive: Callable[[int], PerceptionOutput | None], lane_weight: float = 0.0) -> np.ndarray:
    """The prior ``T0`` aligned with the first images: the global search
    (:func:`~sparseloc.backend.search.global_search`, the prior's noise as its start uncertainty,
    without the road plane) on each of the first ``frames`` images from the prior carried forward
    by the odometry, each result carried back to the first frame; those poses and ``T0`` itself
    are scored on all the frames (:func:`summed_objective`) and the least kept. One image can fit
    a neighbouring lane better than its own (half hidden by a vehicle alongside: aligned with its
    first image alone, the pose graph of drive seed 127 ran a lane over, MAE lat 2.5 m), and the
    local solver from a prior a metre off can settle most of a lane over on every image; a
    second of images seldom fits a wrong pose better than the truth (docs/backend.md, "The
    first images")."""
    sigma = np.maximum(np.asarray(noise_sigma, float), 1e-3)
    seen = list(first_frames(seq, odo, step_of, frames, first, perceive))
    candidates = [np.asarray(T0, float)]
    search = SearchConfig(lane_weight=lane_weight)
    for p, T in seen:
        T_j = global_search(index, seq.camera, p, T0 @ T, sigma, cfg, search).T_world_vehicle
        candidates.append(T_j @ np.linalg.inv(T))
    return candidates[int(np.argmin(summed_objective(index, seq, cfg, T0, sigma, candidates, seen, lane_weight)))]


def searched_start(index: MapIndex, seq: Sequence, cfg: LocalizerConfig, first: PerceptionOutput, T0: np.ndarray,
                   noise_sigma: np.ndarray, odo: Odometry, step_of: dict, frames: int,
                   perceive: Callable[[int], PerceptionOutput | None],
                   lane_weight: float = 0.0) -> tuple[np.ndarray, bool]:
    """The first frame's pose from the global search over the first ``frames`` images.

    Frame j's search (yaw, lateral and longitudinal offsets; on the road plane with the config's
    ``ground_sigma``) starts at the prior carried forward by the odometry; every frame's result,
    carried back to the first frame, is scored on all the frames searched
    (:func:`summed_objective`) and the least kept, even where one image alone was confident: an
    image can be confident about the wrong lane (tuning drive 12, a 3 m / 10° fix: the first four
    images 6.6-7.1 m to the side, confident; the fifth right, and the five together chose it,
    docs/backend.md "Recovery"). ``lane_weight``: the ego-lane term in the search and the
    comparison (:class:`sparseloc.run.RecoveryConfig`). Returns (pose, whether its own image's
    search was confident)."""
    ground = cfg.ground_sigma is not None
    # longitudinal offsets too: a GNSS fix is metres off along the road as well, and a start
    # 7 m short turns into a lateral error at the first corner (docs/backend.md, "Recovery")
    search = SearchConfig(lane_weight=lane_weight, search_lon=True)
    seen: list[tuple[PerceptionOutput, np.ndarray]] = []      # (perception, T_0j) of the frames searched
    candidates: list[np.ndarray] = []
    confident: list[bool] = []
    for p, T_0j in first_frames(seq, odo, step_of, frames, first, perceive):
        res = global_search(index, seq.camera, p, T0 @ T_0j, noise_sigma, cfg, search, ground=ground)
        if not np.isfinite(res.cost):
            continue
        seen.append((p, T_0j))
        candidates.append(res.T_world_vehicle @ np.linalg.inv(T_0j))
        confident.append(res.confident)
    if not candidates:
        return T0, False
    best = int(np.argmin(summed_objective(index, seq, cfg, T0, noise_sigma, candidates, seen, lane_weight)))
    return candidates[best], confident[best]
