"""Polyline and polygon geometry of the ground: arc lengths, offsets and ribbons, lanelet
outlines, and the ground shadows of boxes and trees for a sun direction."""

from __future__ import annotations

import cv2
import numpy as np

from ..maps import HdMap, Lanelet
from .world import Tree

TREE_CROWN_LIFT = 0.75   # crown centre = trunk top + this · crown radius (shadows and renderer)


def dedupe(P: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """(M',D) polyline without consecutive duplicate points."""
    P = np.asarray(P, dtype=float)
    if len(P) < 2:
        return P
    keep = np.concatenate([[True], np.linalg.norm(np.diff(P, axis=0), axis=1) > eps])
    return P[keep]


def arc_length(P: np.ndarray) -> np.ndarray:
    """(M,) cumulative length along a polyline (M,D)."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])


def sub_polyline(P: np.ndarray, s: np.ndarray, a: float, b: float) -> np.ndarray:
    """(K,D) part of polyline P (arc lengths ``s``) between arc lengths a < b."""
    inner = P[(s > a) & (s < b)]
    pa = np.array([np.interp(a, s, P[:, k]) for k in range(P.shape[1])])
    pb = np.array([np.interp(b, s, P[:, k]) for k in range(P.shape[1])])
    return np.concatenate([pa[None], inner, pb[None]])


def vertex_normals(P: np.ndarray) -> np.ndarray:
    """(M,2) left normals at the vertices of a 2D polyline, mitred (length ≤ 2) at corners."""
    d = np.diff(P, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    n_seg = np.stack([-d[:, 1], d[:, 0]], axis=1)
    n = np.concatenate([n_seg[:1], n_seg[:-1] + n_seg[1:], n_seg[-1:]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
    if len(n_seg) > 1:   # miter: 1 / cos(half the turn)
        c = np.einsum("ij,ij->i", n[1:-1], n_seg[:-1])
        n[1:-1] /= np.clip(c, 0.5, 1.0)[:, None]
    return n


def ribbon(P: np.ndarray, offset: float, width: float) -> np.ndarray | None:
    """(2M,2) polygon of a band of ``width`` whose centre is ``offset`` left of polyline P."""
    P = dedupe(np.asarray(P, dtype=float)[:, :2])
    if len(P) < 2:
        return None
    n = vertex_normals(P)
    left = P + n * (offset + width / 2.0)
    right = P + n * (offset - width / 2.0)
    return np.concatenate([left, right[::-1]])


def lanelet_bounds(hd: HdMap, ll: Lanelet) -> tuple[np.ndarray, np.ndarray]:
    """Left and right bound (M,3) of a lanelet, both running in the lanelet's direction."""
    left = hd.lines[ll.left].points
    right = hd.lines[ll.right].points
    return (left[::-1] if ll.left_inverted else left), (right[::-1] if ll.right_inverted else right)


def lanelet_polygon(hd: HdMap, ll: Lanelet) -> np.ndarray:
    """(M,3) outline of a lanelet: its left bound followed by its right bound reversed."""
    left, right = lanelet_bounds(hd, ll)
    return np.concatenate([left, right[::-1]])


def matched_bounds(left: np.ndarray, right: np.ndarray, step: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Two bounds running the same way, resampled to the same K points (K,2) by arc-length fraction."""
    L = max(arc_length(left[:, :2])[-1], arc_length(right[:, :2])[-1])
    n = max(2, int(np.ceil(L / step)) + 1)
    f = np.linspace(0.0, 1.0, n)

    def at(P):
        P = dedupe(P[:, :2])
        s = arc_length(P)
        if s[-1] <= 0:
            return np.repeat(P[:1], n, axis=0)
        return np.stack([np.interp(f * s[-1], s, P[:, k]) for k in range(2)], axis=1)

    return at(left), at(right)


def shadow_polygon_box(corners: np.ndarray, ground_z: float, sun: np.ndarray) -> np.ndarray:
    """(K,2) ground shadow (convex hull) of a box with corners (8,3) for the sun vector (3,)."""
    h = np.maximum(corners[:, 2] - ground_z, 0.0)
    xy = corners[:, :2] - h[:, None] * sun[None, :2] / max(sun[2], 0.05)
    return cv2.convexHull(xy.astype(np.float32)).reshape(-1, 2).astype(float)


def tree_shadow_polygons(tree: Tree, sun: np.ndarray) -> list[np.ndarray]:
    """Ground shadows of a tree's crown (ellipse, 20-gon) and trunk (quad)."""
    b = np.asarray(tree.base, dtype=float)
    k = sun[:2] / max(sun[2], 0.05)
    hc = tree.trunk_height + TREE_CROWN_LIFT * tree.crown_radius
    c = b[:2] - hc * k
    az = np.arctan2(sun[1], sun[0])
    along = np.array([np.cos(az), np.sin(az)])
    perp = np.array([-along[1], along[0]])
    r = tree.crown_radius
    a = np.linspace(0, 2 * np.pi, 21)[:-1]
    stretch = 1.0 / max(sun[2], 0.2)
    crown = c + np.outer(np.cos(a) * r * stretch, along) + np.outer(np.sin(a) * r, perp)
    top = b[:2] - tree.trunk_height * k
    tr = tree.trunk_radius
    trunk = np.stack([b[:2] - perp * tr, b[:2] + perp * tr, top + perp * tr, top - perp * tr])
    return [crown, trunk]
