"""Labels: the drivable-area fill from the map's lanelets, traffic-light boxes, lamp glow and mover shadows."""

from __future__ import annotations

import cv2
import numpy as np

from ...observation import ALTERNATIVE, BACKGROUND, DIRECT
from ..shapes import shadow_polygon_box
from .common import (
    GROUND_NEAR,
    KIND_LIGHT,
    LAMP_LIT,
    LANE_RANGE,
    LIGHT_COLORS,
    LIGHT_RANGE,
    MAX_OCCLUDED,
    MIN_LIGHT_PX,
    NEAR,
    ONE,
    SHIFT,
    Frame,
    LightLabel,
    instance_code,
)
from .geometry import clip_near, project
from .scene import BoxSet


class LabelPainter:
    """Mixin of :class:`~sparseloc.sim.render.renderer.Renderer`: the labels of a frame."""

    # -- labels ---------------------------------------------------------------------------

    def _drivable_fill(self, fr: Frame, direct: set[int], t_img: np.ndarray | None) -> np.ndarray:
        """(H,W) uint8: road-lanelet outlines filled in the image (1), direct ones on top (0).

        ``t_img`` (H,W) is the ground's camera depth (None on flat terrain). On hills a lanelet's
        outline can fold over itself in the image where part of it hides behind a crest (and an
        even-odd fill would punch holes): such a lanelet, one with outline vertices deeper than
        the ground seen at their pixels, is filled as runs of visible triangles between its
        bounds instead, leaving out what is hidden.
        """
        out = np.full((self.H, self.W), BACKGROUND, np.uint8)
        if not len(self._lane_ids):
            return out
        # cull by range and by the frustum (all 8 corners of a lanelet's box outside one plane)
        Bc = fr.to_cam(self._lane_box)                                   # (L,8,3)
        d = np.linalg.norm(self._lane_box.mean(axis=1)[:, :2] - fr.c[:2], axis=1)
        radius = 0.5 * np.linalg.norm(self._lane_box[:, 7] - self._lane_box[:, 0], axis=1)
        ok = (d < LANE_RANGE + radius) & (Bc[:, :, 2] > GROUND_NEAR).any(axis=1)
        ok &= ~np.any(np.all(Bc @ self._frustum.T < 0, axis=1), axis=1)
        sel = np.flatnonzero(ok)
        if not len(sel):
            return out
        Pc = fr.to_cam(self._lane_pts)
        front = Pc[:, 2] > GROUND_NEAR
        uv = project(self._K, np.where(front[:, None], Pc, 1.0))
        hidden = np.zeros(len(Pc), dtype=bool)
        if t_img is not None:
            # a vertex is hidden when its inverse depth is below the ground's at its pixel by
            # more than two pixels' worth of the ground's inverse-depth gradient there (the
            # inverse depth of a plane is affine in the image; one pixel near the horizon can
            # span tens of metres of depth)
            q = np.round(uv).astype(np.int64)
            inside = front & (q[:, 0] >= 1) & (q[:, 0] < self.W - 1) & (q[:, 1] >= 1) & (q[:, 1] < self.H - 1)
            qi = np.flatnonzero(inside)
            if len(qi):
                inv = 1.0 / t_img
                r, c = q[qi, 1], q[qi, 0]
                grad = (np.abs(inv[r + 1, c] - inv[r - 1, c]) + np.abs(inv[r, c + 1] - inv[r, c - 1])) * 0.5
                tol = 2.0 * grad + 0.01 * inv[r, c]
                hidden[qi] = 1.0 / Pc[qi, 2] < inv[r, c] - tol
        any_hidden = np.logical_or.reduceat(hidden, self._lane_off[:-1]) if len(hidden) else hidden
        is_direct = np.isin(self._lane_ids[sel], np.fromiter(direct, dtype=np.int64, count=len(direct)))

        def fill(P_idx: np.ndarray, value: int, convex: bool = False) -> None:
            if front[P_idx].all():
                p = uv[P_idx]
            else:
                P = clip_near(Pc[P_idx], GROUND_NEAR)
                if len(P) < 3:
                    return
                p = project(self._K, P)
            pts = np.round(np.clip(p, -1e6, 1e6) * ONE).astype(np.int32)
            if convex:
                cv2.fillConvexPoly(out, pts, value, cv2.LINE_8, SHIFT)
            else:
                cv2.fillPoly(out, [pts], value, cv2.LINE_8, SHIFT)

        for value, lanes in ((ALTERNATIVE, sel[~is_direct]), (DIRECT, sel[is_direct])):
            for k in lanes.tolist():
                a, b = int(self._lane_off[k]), int(self._lane_off[k + 1])
                if not any_hidden[k]:
                    fill(np.arange(a, b), int(value))
                    continue
                self._fill_visible_runs(a, b, self._lane_zip[k], hidden[a:b], fill, int(value))
        return out

    @staticmethod
    def _fill_visible_runs(a: int, b: int, tri: np.ndarray, hidden: np.ndarray, fill, value: int) -> None:
        """Fill a lanelet (outline points a..b) by its zipper triangles ``tri`` (T,6): runs of
        fully visible triangles as one polygon each, partly hidden triangles one by one, fully
        hidden ones not at all."""
        n = b - a
        nh = hidden[tri[:, :3]].sum(axis=1)
        T = len(tri)
        k = 0
        while k < T:
            if nh[k] == 3:
                k += 1
                continue
            if nh[k] > 0:
                fill(a + tri[k, :3], value, convex=True)
                k += 1
                continue
            e = k
            while e + 1 < T and nh[e + 1] == 0:
                e += 1
            i0, j0 = int(tri[k, 3]), int(tri[k, 4])
            # state after triangle e: one more left or right vertex than at its start
            i1 = int(tri[e, 3] + tri[e, 5])
            j1 = int(tri[e, 4] + 1 - tri[e, 5])
            left = np.arange(i0, i1 + 1)
            right = n - 1 - np.arange(j0, j1 + 1)         # outline indices of right vertices
            fill(a + np.concatenate([left, right[::-1]]), value)
            k = e + 1

    def _light_labels(self, fr: Frame, instance: np.ndarray, drawn: dict[int, list[int]],
                      states: dict) -> list[LightLabel]:
        """Labels of the drawn lights that face the camera within range; ``instance`` (H,W) is
        the frame's instance map (a face pixel is won when it shows the light's own housing)."""
        out: list[LightLabel] = []
        ls = self._lights
        for tid, ids in sorted(drawn.items()):
            i = self._light_index[tid]
            to_cam = fr.c - ls.face[i].mean(axis=0)
            if float(to_cam @ ls.facing[i]) <= 0 or np.linalg.norm(to_cam[:2]) > LIGHT_RANGE or not ids:
                continue
            Fc = fr.to_cam(ls.face[i])
            if np.any(Fc[:, 2] <= NEAR):
                continue
            uv = project(self._K, Fc)
            lo, hi = uv.min(axis=0), uv.max(axis=0)
            x1, y1 = max(lo[0], -0.5), max(lo[1], -0.5)
            x2, y2 = min(hi[0], self.W - 0.5), min(hi[1], self.H - 0.5)
            if x2 <= x1 or y2 - y1 < MIN_LIGHT_PX:
                continue
            truncated = bool(lo[0] < -0.5 or lo[1] < -0.5 or hi[0] > self.W - 0.5 or hi[1] > self.H - 0.5)
            c0, r0 = max(int(np.floor(x1)), 0), max(int(np.floor(y1)), 0)
            c1, r1 = min(int(np.ceil(x2)) + 1, self.W), min(int(np.ceil(y2)) + 1, self.H)
            mask = np.zeros((r1 - r0, c1 - c0), np.uint8)
            cv2.fillConvexPoly(mask, np.round((uv - [c0, r0]) * ONE).astype(np.int32), 1, cv2.LINE_8, SHIFT)
            m = mask.astype(bool)
            total = int(m.sum())
            if total == 0:
                continue
            won = (instance[r0:r1, c0:c1] == instance_code(KIND_LIGHT, tid)) & m
            occ = 1.0 - float(won.sum()) / total
            if occ >= MAX_OCCLUDED:
                continue
            out.append(LightLabel(tid, np.array([x1, y1, x2, y2]), float(occ), truncated, states[tid]))
        return out

    def _glow(self, img: np.ndarray, fr: Frame, labels: list[LightLabel], gains: np.ndarray,
              haze: float) -> None:
        """Add a halo around each visible lit lamp (in place, img (H,W,3) float32)."""
        ls = self._lights
        for lab in labels:
            i = self._light_index[lab.light_id]
            pc = fr.to_cam(ls.lamps[i, LIGHT_COLORS.index(lab.color)][None])[0]
            if pc[2] <= NEAR:
                continue
            u, v = project(self._K, pc[None])[0]
            sigma = max(1.2, 1.6 * self._f * ls.lamp_r[i] / pc[2])
            R = int(np.ceil(3 * sigma))
            c0, c1 = max(int(u) - R, 0), min(int(u) + R + 1, self.W)
            r0, r1 = max(int(v) - R, 0), min(int(v) + R + 1, self.H)
            if c1 <= c0 or r1 <= r0:
                continue
            gx = np.exp(-0.5 * ((np.arange(c0, c1) - u) / sigma) ** 2)
            gy = np.exp(-0.5 * ((np.arange(r0, r1) - v) / sigma) ** 2)
            amp = 0.55 * (1.0 - lab.occluded) * np.exp(-haze * float(np.linalg.norm(pc)))
            img[r0:r1, c0:c1] += (np.outer(gy, gx)[..., None] * amp
                                  * (LAMP_LIT[lab.color] * gains)).astype(np.float32)

    def _mover_shadows(self, fr: Frame, mv: BoxSet) -> np.ndarray:
        """(H,W) uint8 ground shadow of the movers (default sun, like the baked ones)."""
        out = np.zeros((self.H, self.W), np.uint8)
        terrain = self.world.terrain
        for i in range(len(mv.corners)):
            c = mv.corners[i]
            if np.linalg.norm(mv.center[i, :2] - fr.c[:2]) > self.max_distance:
                continue
            gz = float(terrain.height(mv.center[i, 0], mv.center[i, 1]))
            for poly, val in ((shadow_polygon_box(c, gz, self.ground.sun), 215),
                              (c[:4, :2] + 0.08 * (c[:4, :2] - mv.center[i, :2]), 255)):
                P3 = np.column_stack([poly, terrain.height(poly[:, 0], poly[:, 1])])
                P = clip_near(fr.to_cam(P3), GROUND_NEAR)
                if len(P) < 3:
                    continue
                uv = np.clip(project(self._K, P), -1e6, 1e6)
                cv2.fillPoly(out, [np.round(uv * ONE).astype(np.int32)], val, cv2.LINE_AA, SHIFT)
        return out
