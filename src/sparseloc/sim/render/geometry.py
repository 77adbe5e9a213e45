"""Pure geometry of the renderer (boxes, near-plane clipping, projection, painter's order, blur) and the per-frame object canvas."""

from __future__ import annotations

import heapq

import cv2
import numpy as np

from .common import NEAR, ONE, SHIFT


def box_corners(center: np.ndarray, size: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(N,8,3) corners of upright boxes, ordered as :meth:`Box3d.corners`.

    Args:
        center: (N,3); size: (N,3) length, width, height; yaw: (N,).
    """
    l, w, h = size[:, 0] / 2, size[:, 1] / 2, size[:, 2] / 2
    lx = np.stack([-l, l, l, -l], axis=1)
    ly = np.stack([-w, -w, w, w], axis=1)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = center[:, None, 0] + c * lx - s * ly
    y = center[:, None, 1] + s * lx + c * ly
    zb = np.repeat((center[:, 2] - h)[:, None], 4, axis=1)
    bottom = np.stack([x, y, zb], axis=2)
    top = bottom + np.stack([np.zeros_like(h), np.zeros_like(h), 2 * h], axis=1)[:, None, :]
    return np.concatenate([bottom, top], axis=1)


def face_normals(corners: np.ndarray) -> np.ndarray:
    """(N,5,3) outward unit normals of the 4 sides and the top of boxes with corners (N,8,3)."""
    e = np.roll(corners[:, :4, :2], -1, axis=1) - corners[:, :4, :2]      # CCW bottom edges
    n = np.stack([e[..., 1], -e[..., 0], np.zeros(e.shape[:2])], axis=2)
    n /= np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-12)
    top = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (len(corners), 1, 3))
    return np.concatenate([n, top], axis=1)


def clip_near(P: np.ndarray, near: float) -> np.ndarray:
    """Polygon (K,3) in camera coordinates clipped to ``z > near`` (Sutherland–Hodgman); (K',3)."""
    inside = P[:, 2] > near
    if inside.all():
        return P
    if not inside.any():
        return P[:0]
    Q = np.roll(P, -1, axis=0)
    q_in = np.roll(inside, -1)
    cross = inside != q_in
    dz = Q[:, 2] - P[:, 2]
    t = np.zeros(len(P))
    t[cross] = (near - P[cross, 2]) / dz[cross]
    X = P + t[:, None] * (Q - P)
    both = np.stack([P, X], axis=1).reshape(-1, 3)
    keep = np.stack([inside, cross], axis=1).reshape(-1)
    return both[keep]


def project(K: np.ndarray, P: np.ndarray) -> np.ndarray:
    """(N,2) pixels of camera-frame points (N,3) with z > 0."""
    z = P[:, 2]
    x, y = P[:, 0] / z, P[:, 1] / z
    return np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=1)


def ray_box_entry(o: np.ndarray, d: np.ndarray, ctr: np.ndarray, u: np.ndarray, v: np.ndarray,
                   half: np.ndarray, zlo: np.ndarray, zhi: np.ndarray) -> np.ndarray:
    """(P,) ray parameter where rays o + s·d (o (3,), d (P,3)) enter upright boxes (footprint
    centre ctr (P,2), unit axes u, v (P,2), half sizes (P,2), z range); inf where they miss."""
    rel = o[:2] - ctr
    lo_ = np.stack([np.einsum("pd,pd->p", rel, u), np.einsum("pd,pd->p", rel, v),
                    np.full(len(d), o[2])], axis=1)
    dl = np.stack([np.einsum("pd,pd->p", d[:, :2], u), np.einsum("pd,pd->p", d[:, :2], v), d[:, 2]],
                  axis=1)
    bmin = np.stack([-half[:, 0], -half[:, 1], zlo], axis=1)
    bmax = np.stack([half[:, 0], half[:, 1], zhi], axis=1)
    safe = np.where(np.abs(dl) > 1e-12, dl, 1e-12)
    t1, t2 = (bmin - lo_) / safe, (bmax - lo_) / safe
    enter = np.minimum(t1, t2).max(axis=1)
    leave = np.maximum(t1, t2).min(axis=1)
    return np.where((enter <= leave) & (leave > 0), np.maximum(enter, 0.0), np.inf)


def paint_order(corners: np.ndarray, cam: np.ndarray, bbox: np.ndarray,
                pixel_ray=None) -> np.ndarray:
    """Draw order (far to near) of upright boxes (M,8,3) seen from ``cam`` (3,).

    Boxes whose image boxes ``bbox`` (M,4: u0, v0, u1, v1) overlap are ordered by a plane that
    separates them, a footprint edge normal or the vertical: the box on the camera's side is in
    front. That is exact for boxes that do not intersect. An intersecting pair is ordered by the
    ray through the centre of its image overlap (``pixel_ray``: (P,2) pixels → (P,3) world
    directions; the box it enters first is in front), else by the distance of nearest points.
    The pairs are then sorted topologically, farthest first among the free ones; cycles are
    broken by distance.
    """
    M = len(corners)
    if M == 0:
        return np.zeros(0, dtype=int)
    fp = corners[:, :4, :2]
    zlo, zhi = corners[:, 0, 2], corners[:, 4, 2]
    ctr = fp.mean(axis=1)
    u = fp[:, 1] - fp[:, 0]
    v = fp[:, 3] - fp[:, 0]
    lu = np.maximum(np.linalg.norm(u, axis=1), 1e-9)
    lv = np.maximum(np.linalg.norm(v, axis=1), 1e-9)
    u, v = u / lu[:, None], v / lv[:, None]
    rel = cam[:2] - ctr
    du = np.maximum(np.abs(np.einsum("ij,ij->i", rel, u)) - lu / 2, 0.0)
    dv = np.maximum(np.abs(np.einsum("ij,ij->i", rel, v)) - lv / 2, 0.0)
    dz = np.maximum(np.maximum(zlo - cam[2], cam[2] - zhi), 0.0)
    near_d = np.sqrt(du**2 + dv**2 + dz**2)
    centre_d = np.hypot(np.linalg.norm(rel, axis=1), 0.5 * (zlo + zhi) - cam[2])

    ov = ((bbox[:, None, 0] < bbox[None, :, 2]) & (bbox[None, :, 0] < bbox[:, None, 2])
          & (bbox[:, None, 1] < bbox[None, :, 3]) & (bbox[None, :, 1] < bbox[:, None, 3]))
    I, J = np.nonzero(np.triu(ov, 1))
    succ: list[list[int]] = [[] for _ in range(M)]
    indeg = np.zeros(M, dtype=np.int64)
    if len(I):
        axes = np.stack([u[I], v[I], u[J], v[J]], axis=1)                  # (P,4,2)
        pi = np.einsum("pkd,pad->pak", fp[I], axes)                       # (P,4 axes,4 corners)
        pj = np.einsum("pkd,pad->pak", fp[J], axes)
        pc = np.einsum("pad,d->pa", axes, cam[:2])
        lo_i = np.concatenate([pi.min(2), zlo[I, None]], 1)
        hi_i = np.concatenate([pi.max(2), zhi[I, None]], 1)
        lo_j = np.concatenate([pj.min(2), zlo[J, None]], 1)
        hi_j = np.concatenate([pj.max(2), zhi[J, None]], 1)
        pc = np.concatenate([pc, np.full((len(I), 1), cam[2])], 1)
        i_low = hi_i < lo_j                                  # i below j along the axis
        j_low = hi_j < lo_i
        sep = i_low | j_low
        # camera on i's side of the separating plane → i in front
        i_front_axis = np.where(i_low, pc < 0.5 * (hi_i + lo_j), pc > 0.5 * (hi_j + lo_i))
        any_sep = sep.any(axis=1)
        i_front = i_front_axis[np.arange(len(I)), np.argmax(sep, axis=1)]
        rest = np.flatnonzero(~any_sep)
        if len(rest):
            a, b = I[rest], J[rest]
            fallback = near_d[a] < near_d[b]
            if pixel_ray is not None:
                lo = np.maximum(bbox[a, :2], bbox[b, :2])
                hi = np.minimum(bbox[a, 2:], bbox[b, 2:])
                px = 0.5 * (lo + hi)                     # centre of the image overlap
                d = pixel_ray(px)
                half = lambda k: np.stack([lu[k], lv[k]], axis=1) / 2  # noqa: E731
                ta = ray_box_entry(cam, d, ctr[a], u[a], v[a], half(a), zlo[a], zhi[a])
                tb = ray_box_entry(cam, d, ctr[b], u[b], v[b], half(b), zlo[b], zhi[b])
                both = np.isfinite(ta) & np.isfinite(tb)
                fallback = np.where(both, ta < tb, fallback)
            i_front[rest] = fallback
        back = np.where(i_front, J, I)
        front = np.where(i_front, I, J)
        srt = np.argsort(back, kind="stable")
        fronts = front[srt].tolist()
        starts = np.searchsorted(back[srt], np.arange(M + 1)).tolist()
        succ = [fronts[starts[k]:starts[k + 1]] for k in range(M)]
        indeg = np.bincount(front, minlength=M)
    return topological(succ, indeg.tolist(), centre_d.tolist())


def topological(succ: list[list[int]], indeg: list[int], dist: list[float]) -> np.ndarray:
    """Kahn's order of a graph (edges back → front), farthest first among the free nodes;
    a cycle is broken by releasing its farthest node."""
    M = len(indeg)
    heap = [(-dist[k], k) for k in range(M) if indeg[k] == 0]
    heapq.heapify(heap)
    done = [False] * M
    order: list[int] = []
    while len(order) < M:
        if not heap:
            k = max((k for k in range(M) if not done[k]), key=lambda k: dist[k])
            heapq.heappush(heap, (-dist[k], k))
        _, k = heapq.heappop(heap)
        if done[k]:
            continue
        done[k] = True
        order.append(k)
        for f in succ[k]:
            indeg[f] -= 1
            if indeg[f] == 0 and not done[f]:
                heapq.heappush(heap, (-dist[f], f))
    return np.array(order, dtype=int)


def zipper(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Triangles between two bounds (L,3)/(R,3) running the same way, walking both by arc-length
    fraction: (T,6) rows of three indices into their outline ``left + right[::-1]``, then the
    left and right vertex the triangle starts from and 1 if it advances on the left (0: right).
    The union of triangles a..b is the outline of left[i_a..i_b'] and right[j_a..j_b']."""
    nl, nr = len(left), len(right)

    def frac(P):
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P[:, :2], axis=0), axis=1))])
        return s / s[-1] if s[-1] > 0 else np.linspace(0, 1, len(P))

    fl, fr = frac(left), frac(right)
    R = lambda j: nl + nr - 1 - j  # noqa: E731  (index of right vertex j in the outline)
    out, i, j = [], 0, 0
    while i < nl - 1 or j < nr - 1:
        if j == nr - 1 or (i < nl - 1 and fl[i + 1] <= fr[j + 1]):
            out.append((i, i + 1, R(j), i, j, 1))
            i += 1
        else:
            out.append((i, R(j + 1), R(j), i, j, 0))
            j += 1
    return np.array(out, dtype=np.int64).reshape(-1, 6)


def linear_blur(img: np.ndarray, length: float, angle: float) -> np.ndarray:
    """Linear motion blur of ``length`` px along ``angle`` (rad from u), by repeated halving:
    the average of 2^k copies spread evenly over the length (O(log length) passes)."""
    if length < 0.75:
        return img
    d = np.array([np.cos(angle), np.sin(angle)])
    out = img
    step = length / 2.0
    H, W = img.shape[:2]
    while step >= 0.5:
        M = np.array([[1.0, 0.0, d[0] * step / 2], [0.0, 1.0, d[1] * step / 2]], dtype=np.float32)
        Mi = np.array([[1.0, 0.0, -d[0] * step / 2], [0.0, 1.0, -d[1] * step / 2]], dtype=np.float32)
        a = cv2.warpAffine(out, M, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        b = cv2.warpAffine(out, Mi, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        out = cv2.addWeighted(a, 0.5, b, 0.5, 0.0)
        step /= 2.0
    return out




class Canvas:
    """Object-id buffer of one frame with, per id, its colour, plane and instance code.

    The plane q (3,) gives the inverse camera depth at pixel (u, v) as ``q · (u, v, 1)``.
    Ids are allocated in bulk (their values carry no order); drawing happens in paint order
    by :meth:`run` on lists of commands.
    """

    CAP = 65535

    def __init__(self, H: int, W: int, K: np.ndarray):
        self.H, self.W, self.K = H, W, K
        self.ids = np.zeros((H, W), np.uint16)
        self.colors = np.zeros((self.CAP, 3), np.float32)
        self.planes = np.zeros((self.CAP, 3), np.float32)
        self.inst = np.full(self.CAP, -1, np.int32)
        self.emissive = np.zeros(self.CAP, bool)
        self.n = 1

    def alloc(self, colors: np.ndarray, planes: np.ndarray, inst, emissive=False) -> np.ndarray:
        """Ids (n,) for n primitives with colours (n,3), planes (n,3), instance codes (n,) and
        whether each glows itself (bool or (n,): lit lamps, lit windows); 0 (draw nothing) once
        the buffer is full."""
        n = len(colors)
        if self.n + n > self.CAP:
            return np.zeros(n, dtype=np.int64)
        out = np.arange(self.n, self.n + n)
        self.colors[out] = colors
        self.planes[out] = planes
        self.inst[out] = inst
        self.emissive[out] = emissive
        self.n += n
        return out

    def convex(self, Pc: np.ndarray, oid: int) -> bool:
        """Fill a convex polygon (K,3) given in camera coordinates, clipped at the near plane."""
        if oid == 0:
            return False
        P = clip_near(Pc, NEAR)
        if len(P) < 3:
            return False
        uv = np.clip(project(self.K, P), -1e6, 1e6)
        cv2.fillConvexPoly(self.ids, np.round(uv * ONE).astype(np.int32), oid, cv2.LINE_8, SHIFT)
        return True

    def run(self, cmds: list) -> None:
        """Execute draw commands: (0, pts (K,2) int, id) convex polygon; (1, [pts], id) polygons;
        (2, (u, v), r, id) disc (fixed point); (3, Pc (K,3), id) polygon clipped at the near plane."""
        ids = self.ids
        for c in cmds:
            op = c[0]
            if op == 0:
                cv2.fillConvexPoly(ids, c[1], c[2], cv2.LINE_8, SHIFT)
            elif op == 1:
                cv2.fillPoly(ids, c[1], c[2], cv2.LINE_8, SHIFT)
            elif op == 2:
                cv2.circle(ids, c[1], c[2], c[3], -1, cv2.LINE_8, SHIFT)
            else:
                self.convex(c[1], c[2])

    def luts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.colors[:self.n], self.planes[:self.n], self.inst[:self.n]
