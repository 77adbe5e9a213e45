"""Objects: boxes, trees and traffic-light housings drawn far to near into the frame's canvas."""

from __future__ import annotations

import numpy as np

from .common import (
    FACES,
    INSTANCE_STRIDE,
    KIND_BOX,
    KIND_LIGHT,
    KIND_MOVER,
    KIND_TREE,
    LAMP_LIT,
    LAMP_OFF,
    LIGHT_COLORS,
    NEAR,
    ONE,
    TRUNK,
    Frame,
)
from .geometry import Canvas, paint_order, project
from .scene import BoxSet


class ObjectPainter:
    """Mixin of :class:`~sparseloc.sim.render.renderer.Renderer`: the objects of a frame."""

    # -- objects --------------------------------------------------------------------------

    def _cull(self, fr: Frame, center: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """Indices of bounding spheres (N,3)/(N,) inside the view frustum and range."""
        if not len(center):
            return np.zeros(0, dtype=int)
        d = np.linalg.norm(center[:, :2] - fr.c[:2], axis=1)
        pc = fr.to_cam(center)
        ok = (d < self.max_distance + radius) & (pc[:, 2] > NEAR - radius)
        ok &= np.all(pc @ self._frustum.T > -radius[:, None], axis=1)
        return np.flatnonzero(ok)

    def _pixel_ray(self, fr: Frame):
        """Function of pixels (P,2) → world ray directions (P,3) of this frame."""
        def ray(px: np.ndarray) -> np.ndarray:
            return np.column_stack([px, np.ones(len(px))]) @ self._Kinv.T @ fr.R.T
        return ray

    def _draw_objects(self, fr: Frame, movers: BoxSet, states: dict,
                      canvas: Canvas) -> dict[int, list[int]]:
        """Draw every visible object far to near; returns the canvas ids of each light's face."""
        sets = [(KIND_BOX, self._boxes.corners, self._cull(fr, self._boxes.center, self._boxes.radius)),
                (KIND_MOVER, movers.corners, self._cull(fr, movers.center, movers.radius)),
                (KIND_TREE, self._trees.boxes, self._cull(fr, self._trees.center, self._trees.radius)),
                (KIND_LIGHT, self._lights.boxes, self._cull(fr, self._lights.center, self._lights.radius))]
        kinds = np.concatenate([np.full(len(i), k) for k, _, i in sets]).astype(int)
        index = np.concatenate([i for _, _, i in sets]).astype(int)
        if not len(index):
            return {}
        Cw = np.concatenate([c[i] for _, c, i in sets])
        Cc = fr.to_cam(Cw)
        front = Cc[:, :, 2] > NEAR
        uv = project(self._K, np.where(front[..., None], Cc, 1.0).reshape(-1, 3)).reshape(-1, 8, 2)
        bbox = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1)
        bbox[~front.all(axis=1)] = [-1.0, -1.0, self.W + 1.0, self.H + 1.0]
        keep = np.flatnonzero((bbox[:, 2] > -1) & (bbox[:, 0] < self.W) & (bbox[:, 3] > -1)
                              & (bbox[:, 1] < self.H) & front.any(axis=1))
        kinds, index, Cw, Cc, uv, front, bbox = (a[keep] for a in (kinds, index, Cw, Cc, uv, front, bbox))
        cmds: list[list] = [[] for _ in range(len(kinds))]
        self._box_commands(fr, canvas, kinds, index, Cw, Cc, uv, front, movers, cmds)
        self._tree_commands(fr, canvas, kinds, index, cmds)
        light_ids = self._light_commands(fr, canvas, kinds, index, states, cmds)
        for k in paint_order(Cw, fr.c, bbox, self._pixel_ray(fr)).tolist():
            canvas.run(cmds[k])
        return light_ids

    def _face_planes(self, fr: Frame, N: np.ndarray, Pc: np.ndarray):
        """Planes (B,F,3) of faces with world normals N (B,F,3) through camera points Pc (B,F,3),
        and whether each face is not seen edge-on (B,F)."""
        n_c = N @ fr.R
        d = np.einsum("bfk,bfk->bf", n_c, Pc)
        ok = np.abs(d) > 1e-6
        return (n_c @ self._Kinv) / np.where(ok, d, 1.0)[..., None], ok

    def _box_commands(self, fr, canvas, kinds, index, Cw, Cc, uv, front, movers, cmds) -> None:
        """Draw commands of the candidate boxes (static and movers): faces, then their decals."""
        sel = np.flatnonzero((kinds == KIND_BOX) | (kinds == KIND_MOVER))
        if not len(sel):
            return
        static = kinds[sel] == KIND_BOX
        idx = index[sel]
        bs = self._boxes
        N = np.empty((len(sel), 5, 3))
        col = np.empty((len(sel), 3), np.float32)
        if static.any():
            N[static] = bs.normals[idx[static]]
            col[static] = bs.color[idx[static]]
        if (~static).any():
            N[~static] = movers.normals[idx[~static]]
            col[~static] = movers.color[idx[~static]]
        Pw, Pc = Cw[sel], Cc[sel]
        vis = np.einsum("bfk,bfk->bf", N, fr.c - Pw[:, FACES[:, 0]]) > 1e-6
        shade = fr.shade(N)                                             # (B,5)
        planes, ok = self._face_planes(fr, N, Pc[:, FACES[:, 0]])
        vis &= ok
        colors = col[:, None, :] * shade[..., None]
        kind_names = [bs.kinds[i] if s else movers.kinds[i] for s, i in zip(static.tolist(), idx.tolist())]
        colors[np.array([k == "building" for k in kind_names]), 4] *= 0.8   # darker roofs
        inst = np.where(static, KIND_BOX, KIND_MOVER) * INSTANCE_STRIDE + idx
        vb, vf = np.nonzero(vis)
        fid = np.zeros((len(sel), 5), dtype=np.int64)
        fid[vb, vf] = canvas.alloc(colors[vb, vf], planes[vb, vf], inst[vb])
        face_front = front[sel][:, FACES].all(axis=2)
        face_pts = np.ascontiguousarray(np.round(uv[sel][:, FACES] * ONE), dtype=np.int32)
        # decals of the visible faces: transformed, projected and given ids at once
        groups, quads = [], []
        for j, f in zip(vb.tolist(), vf.tolist()):
            dec = (bs if static[j] else movers).decals[idx[j]]
            for q, rgb, reflective, emissive in dec.get(f, ()):
                groups.append((j, f, len(q), rgb, reflective, emissive))
                quads.append(q)
        dec_cmds: dict = {}
        if quads:
            Q = np.concatenate(quads)
            Qc = fr.to_cam(Q)
            ok = (Qc[:, :, 2] > NEAR).all(axis=1)
            puv = project(self._K, np.where(ok[:, None, None], Qc, 1.0).reshape(-1, 3)).reshape(-1, 4, 2)
            # details lower than ~1.6 px are left out (a plain facade)
            ok &= self._f * np.abs(Q[:, 2, 2] - Q[:, 0, 2]) / np.maximum(Qc[:, :, 2].max(axis=1), 1.0) >= 1.6
            ok &= ((puv[:, :, 0].max(1) > -1) & (puv[:, :, 0].min(1) < self.W)
                   & (puv[:, :, 1].max(1) > -1) & (puv[:, :, 1].min(1) < self.H))
            pts = np.ascontiguousarray(np.round(np.clip(puv, -1e6, 1e6) * ONE), dtype=np.int32)
            off = np.cumsum([0] + [g[2] for g in groups])
            gj = np.array([g[0] for g in groups])
            gf = np.array([g[1] for g in groups])
            gs = shade[gj, gf]
            grgb = np.array([g[3] for g in groups]) * np.where([g[4] for g in groups], gs ** 0.3, gs)[:, None]
            gid = canvas.alloc(grgb, planes[gj, gf], inst[gj], np.array([g[5] for g in groups])).tolist()
            n_ok = np.add.reduceat(ok, off[:-1]).tolist()
            off = off.tolist()
            for gi, (j, f, _, _, _, _) in enumerate(groups):
                if n_ok[gi]:
                    a, b = off[gi], off[gi + 1]
                    dec_cmds.setdefault((j, f), []).append((1, list(pts[a:b][ok[a:b]]), gid[gi]))
        pos = sel.tolist()
        for j, f in zip(vb.tolist(), vf.tolist()):
            c = cmds[pos[j]]
            if face_front[j, f]:
                c.append((0, face_pts[j, f], int(fid[j, f])))
            else:
                c.append((3, Pc[j, FACES[f]], int(fid[j, f])))
            c.extend(dec_cmds.get((j, f), ()))

    def _tree_commands(self, fr: Frame, canvas: Canvas, kinds, index, cmds) -> None:
        """Draw commands of the candidate trees: a trunk facing the camera, then crown discs
        far to near."""
        sel = np.flatnonzero(kinds == KIND_TREE)
        if not len(sel):
            return
        ts = self._trees
        idx = index[sel]
        n = len(idx)
        x, y, z0, z1 = ts.trunk[idx].T
        view = np.column_stack([x - fr.c[0], y - fr.c[1]])
        nv = np.maximum(np.linalg.norm(view, axis=1), 1e-6)
        p = np.column_stack([-view[:, 1], view[:, 0], np.zeros(n)]) / nv[:, None] * ts.trunk_r[idx, None]
        b = np.column_stack([x, y, z0])
        up = np.column_stack([np.zeros((n, 2)), z1 - z0])
        trunk_c = fr.to_cam(np.stack([b - p, b + p, b + p + up, b - p + up], axis=1))   # (T,4,3)
        t_front = (trunk_c[:, :, 2] > NEAR).all(axis=1)
        t_pts = np.ascontiguousarray(np.round(np.clip(project(self._K, np.where(
            trunk_c[..., 2:] > NEAR, trunk_c, 1.0).reshape(-1, 3)), -1e6, 1e6) * ONE).reshape(-1, 4, 2),
            dtype=np.int32)
        tz = fr.to_cam(np.column_stack([x, y, 0.5 * (z0 + z1)]))[:, 2]
        n_view = np.column_stack([-view / nv[:, None], np.zeros(n)])
        inst = KIND_TREE * INSTANCE_STRIDE + idx
        fronto = lambda z: np.column_stack([np.zeros((len(z), 2)), 1.0 / np.maximum(z, NEAR)])  # noqa: E731
        tid = canvas.alloc(TRUNK[None] * fr.shade(n_view)[:, None], fronto(tz), inst)
        Bc = fr.to_cam(ts.blob_c[idx])                                      # (T,B,3)
        r = ts.blob_r[idx]
        nb = r.shape[1]
        ok = Bc[:, :, 2] - r > NEAR
        buv = project(self._K, np.where(ok[..., None], Bc, 1.0).reshape(-1, 3)).reshape(n, nb, 2)
        rpx = self._f * r / np.where(ok, Bc[:, :, 2], 1.0)
        ok &= ((buv[..., 0] + rpx > -1) & (buv[..., 0] - rpx < self.W)
               & (buv[..., 1] + rpx > -1) & (buv[..., 1] - rpx < self.H))
        # level of detail: discs of less than ~1.5 px are dropped (the core disc stays)
        ok[:, 1:] &= rpx[:, 1:] >= 1.5
        bcol = ts.color[idx][:, None, :] * (fr.shade(ts.blob_n[idx]) * ts.tone[idx])[..., None]
        bid = canvas.alloc(bcol.reshape(-1, 3), fronto((Bc[:, :, 2] - 0.5 * r).ravel()),
                           np.repeat(inst, nb)).reshape(n, nb)
        cu = np.round(np.clip(buv, -1e6, 1e6) * ONE).astype(np.int64)
        rad = np.maximum(np.round(np.minimum(rpx, 1e5) * ONE), 1).astype(np.int64)
        order = np.argsort(-Bc[:, :, 2], axis=1)
        for j, k in enumerate(sel.tolist()):
            c = cmds[k]
            c.append((0, t_pts[j], int(tid[j])) if t_front[j] else (3, trunk_c[j], int(tid[j])))
            for bb in order[j].tolist():
                if ok[j, bb]:
                    c.append((2, (int(cu[j, bb, 0]), int(cu[j, bb, 1])), int(rad[j, bb]), int(bid[j, bb])))

    def _light_commands(self, fr: Frame, canvas: Canvas, kinds, index, states,
                        cmds) -> dict[int, list[int]]:
        """Draw commands of the candidate traffic lights: the housing, then three lamps on its
        front face; returns the ids of each light's front face and lamps."""
        sel = np.flatnonzero(kinds == KIND_LIGHT)
        out: dict[int, list[int]] = {}
        if not len(sel):
            return out
        ls = self._lights
        idx = index[sel]
        n = len(idx)
        N = ls.normals[idx]
        Pw = ls.boxes[idx]
        Pc = fr.to_cam(Pw)
        vis = np.einsum("bfk,bfk->bf", N, fr.c - Pw[:, FACES[:, 0]]) > 1e-6
        planes, ok = self._face_planes(fr, N, Pc[:, FACES[:, 0]])
        vis &= ok
        shade = fr.shade(N)
        is_front = np.arange(5)[None] == ls.front[idx][:, None]
        front_col = np.array([22.0, 22.0, 24.0]) * np.maximum(shade, 0.6)[..., None]
        housing = np.where(is_front[..., None], front_col, np.array([34.0, 35.0, 37.0]) * shade[..., None])
        inst = KIND_LIGHT * INSTANCE_STRIDE + ls.ids[idx]
        vb, vf = np.nonzero(vis)
        fid = np.zeros((n, 5), dtype=np.int64)
        fid[vb, vf] = canvas.alloc(housing[vb, vf], planes[vb, vf], inst[vb])
        Rc = fr.to_cam(ls.rings[idx])                                       # (L,3,12,3)
        r_front = (Rc[..., 2] > NEAR).all(axis=2)
        r_pts = np.ascontiguousarray(np.round(np.clip(project(self._K, np.where(
            Rc[..., 2:] > NEAR, Rc, 1.0).reshape(-1, 3)), -1e6, 1e6) * ONE).reshape(n, 3, 12, 2),
            dtype=np.int32)
        fplane = planes[np.arange(n), ls.front[idx]]
        fshade = np.maximum(shade[np.arange(n), ls.front[idx]], 0.6)
        lamp_col = np.array([[(LAMP_LIT if name == states[int(ls.ids[i])] else LAMP_OFF)[name]
                              * (1.0 if name == states[int(ls.ids[i])] else fshade[j])
                              for name in LIGHT_COLORS] for j, i in enumerate(idx.tolist())])
        lit = np.array([[name == states[int(ls.ids[i])] for name in LIGHT_COLORS] for i in idx.tolist()])
        lid = canvas.alloc(lamp_col.reshape(-1, 3), np.repeat(fplane, 3, axis=0),
                           np.repeat(inst, 3), lit.ravel()).reshape(n, 3)
        fr_face = ls.front[idx]
        last = np.lexsort((vf == fr_face[vb], vb))       # per light, its front face last
        for j, f in zip(vb[last].tolist(), vf[last].tolist()):
            c = cmds[int(sel[j])]
            face = Pc[j, FACES[f]]
            if (face[:, 2] > NEAR).all():
                c.append((0, np.ascontiguousarray(np.round(project(self._K, face) * ONE), dtype=np.int32),
                          int(fid[j, f])))
            else:
                c.append((3, face, int(fid[j, f])))
            if f == ls.front[idx[j]]:
                tid = int(ls.ids[idx[j]])
                out[tid] = [int(fid[j, f])] + [int(v) for v in lid[j]]
                for k in range(3):
                    lamp_id = int(lid[j, k])
                    c.append((0, r_pts[j, k], lamp_id) if r_front[j, k] else (3, Rc[j, k], lamp_id))
        return out
