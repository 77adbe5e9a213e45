"""The static scene, prepared once per world: boxes with their decals, trees, traffic-light housings as arrays."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ...maps import HdMap
from ..shapes import TREE_CROWN_LIFT
from ..world import Box3d
from .geometry import box_corners, face_normals


@dataclass
class BoxSet:
    """Upright boxes as arrays: corners (N,8,3), normals (N,5,3), colour (N,3), kinds (N,)."""

    corners: np.ndarray
    normals: np.ndarray
    color: np.ndarray
    kinds: list
    center: np.ndarray
    radius: np.ndarray
    decals: list   # per box: {face: [(quads (K,4,3), rgb (3,), reflective: bool, emissive: bool)]}


def box_set(boxes: Sequence[Box3d], terrain, sink: bool, seed: int, decorate: bool = True) -> BoxSet:
    """Arrays of ``boxes``; with ``sink`` buildings reach below the terrain under all their
    corners (on hills); decals (windows, car glass) seeded per box index."""
    n = len(boxes)
    if n == 0:
        z = np.zeros((0, 8, 3))
        return BoxSet(z, np.zeros((0, 5, 3)), np.zeros((0, 3)), [], np.zeros((0, 3)), np.zeros(0), [])
    center = np.array([np.asarray(b.center, dtype=float) for b in boxes]).reshape(n, 3)
    size = np.array([np.asarray(b.size, dtype=float) for b in boxes]).reshape(n, 3)
    yaw = np.array([float(b.yaw) for b in boxes])
    if not (np.all(np.isfinite(center)) and np.all(np.isfinite(size)) and np.all(np.isfinite(yaw))):
        raise ValueError("boxes: centre, size and yaw must be finite")
    if np.any(size <= 0):
        raise ValueError("boxes: sizes must be positive")
    corners = box_corners(center, size, yaw)
    kinds = [b.kind for b in boxes]
    if sink:   # on hills, push buildings' bottoms under the terrain (the ground hides the rest)
        for i, k in enumerate(kinds):
            if k == "building":
                g = terrain.height(corners[i, :4, 0], corners[i, :4, 1])
                corners[i, :4, 2] = min(corners[i, 0, 2], float(g.min()) - 0.3)
    color = np.array([b.color for b in boxes], dtype=np.float32).reshape(n, 3)
    radius = 0.5 * np.linalg.norm(size, axis=1) + 0.5
    decals = []
    for i in range(n):
        rng = np.random.default_rng([seed, 0x626F78, i])
        decals.append(box_decals(corners[i], kinds[i], terrain, rng) if decorate else {})
    return BoxSet(corners, face_normals(corners), color, kinds, center, radius, decals)


def quad(a: np.ndarray, e: np.ndarray, s0, s1, z0, z1) -> np.ndarray:
    """(K,4,3) quads on a vertical face from bottom corner ``a`` along edge ``e`` (3,)."""
    s0, s1, z0, z1 = (np.atleast_1d(np.asarray(x, dtype=float)) for x in (s0, s1, z0, z1))
    out = np.empty((len(s0), 4, 3))
    for k, (s, z) in enumerate(((s0, z0), (s1, z0), (s1, z1), (s0, z1))):
        out[:, k, :2] = a[:2] + s[:, None] * e[:2]
        out[:, k, 2] = z
    return out


def box_decals(corners: np.ndarray, kind: str, terrain, rng: np.random.Generator) -> dict:
    """Flat details on the side faces of a box: building windows; car glass and wheels.

    Returns ``{face: [(quads (K,4,3), rgb (3,), reflective, emissive)]}`` in world coordinates,
    slightly in front of the face (emissive: lit windows and car lamps, which glow at night).
    Faces 0..3 are the sides of :data:`FACES`.
    """
    out: dict[int, list] = {}
    zb, zt = corners[0, 2], corners[4, 2]
    H = zt - zb
    if kind == "building":
        floor = rng.uniform(2.8, 3.5)
        spacing = rng.uniform(2.3, 3.6)
        win_w = spacing * rng.uniform(0.35, 0.6)
        win_h = floor * rng.uniform(0.42, 0.6)
        glass = np.array([rng.uniform(35, 60), rng.uniform(45, 70), rng.uniform(60, 85)])
        shop = rng.random() < 0.5
        for f in range(4):
            a, b = corners[f], corners[(f + 1) % 4]
            e = b - a
            L = float(np.linalg.norm(e[:2]))
            ncol = int((L - 1.0) // spacing)
            mid = 0.5 * (a + b)
            zg = float(terrain.height(mid[0], mid[1]))
            nfl = int((zt - zg - 0.8) // floor)
            if ncol < 1 or nfl < 1:
                continue
            nrm = np.array([e[1], -e[0], 0.0]) / L
            s_c = (np.arange(ncol) - (ncol - 1) / 2.0) * spacing / L + 0.5
            rows = np.arange(nfl)
            z0 = zg + rows * floor + 0.95
            keep = z0 + win_h < zt - 0.4
            z0 = z0[keep]
            if not len(z0):
                continue
            S, Z = np.meshgrid(s_c, z0)
            S, Z = S.ravel(), Z.ravel()
            hw = win_w / 2 / L
            q = quad(a + nrm * 0.03, e, S - hw, S + hw, Z, Z + win_h)
            if shop and Z.min() < zg + 1.5:     # ground floor: wide shop windows
                g = Z < zg + 1.5
                q[g] = quad(a + nrm * 0.03, e, S[g] - 0.42 * spacing / L, S[g] + 0.42 * spacing / L,
                             zg + 0.4, zg + 2.6)
            bright = rng.random(len(q)) < 0.35
            lst = []
            if (~bright).any():
                lst.append((q[~bright], glass, True, False))
            if bright.any():
                lst.append((q[bright], glass * 1.9 + 25, True, True))
            out[f] = lst
    elif kind == "car":
        for f in range(4):
            a, b = corners[f], corners[(f + 1) % 4]
            e = b - a
            L = float(np.linalg.norm(e[:2]))
            nrm = np.array([e[1], -e[0], 0.0]) / max(L, 1e-9)
            a2 = a + nrm * 0.02
            lst = []
            if f in (0, 2):   # long sides: side windows and two wheels
                lst.append((quad(a2, e, 0.18, 0.82, zb + 0.58 * H, zb + 0.9 * H),
                            np.array([28.0, 33.0, 40.0]), True, False))
                lst.append((quad(a2, e, [0.12, 0.7], [0.3, 0.88], zb, zb + 0.3 * H),
                            np.array([16.0, 16.0, 16.0]), False, False))
            else:             # front (1) and back (3): wind screen, head or tail lights
                lst.append((quad(a2, e, 0.1, 0.9, zb + 0.58 * H, zb + 0.9 * H),
                            np.array([28.0, 33.0, 40.0]), True, False))
                lamp = np.array([225.0, 225.0, 210.0]) if f == 1 else np.array([150.0, 18.0, 16.0])
                lamps = quad(a2, e, [0.06, 0.78], [0.22, 0.94], zb + 0.4 * H, zb + 0.52 * H)
                lst.append((lamps, lamp, False, True))
            out[f] = lst
    return out


@dataclass
class TreeSet:
    """Trees as arrays: ordering boxes (N,8,3), trunk (N,4: x, y, z0, z1), trunk radius (N,),
    crown discs (N,B,3) centres, (N,B) radii, (N,B,3) outward directions, colour (N,3)."""

    boxes: np.ndarray
    trunk: np.ndarray
    trunk_r: np.ndarray
    blob_c: np.ndarray
    blob_r: np.ndarray
    blob_n: np.ndarray
    color: np.ndarray
    center: np.ndarray
    radius: np.ndarray
    tone: np.ndarray      # (N,B) brightness variation of the discs


def tree_set(trees, seed: int, n_blobs: int = 12) -> TreeSet:
    """Arrays of ``trees``: each crown a large core disc and ``n_blobs - 1`` smaller ones around
    it (seeded), for a leafy outline."""
    n = len(trees)
    if n == 0:
        return TreeSet(np.zeros((0, 8, 3)), np.zeros((0, 4)), np.zeros(0), np.zeros((0, n_blobs, 3)),
                        np.zeros((0, n_blobs)), np.zeros((0, n_blobs, 3)), np.zeros((0, 3)),
                        np.zeros((0, 3)), np.zeros(0), np.zeros((0, n_blobs)))
    base = np.array([np.asarray(t.base, dtype=float) for t in trees]).reshape(n, 3)
    th = np.array([t.trunk_height for t in trees], dtype=float)
    tr = np.array([t.trunk_radius for t in trees], dtype=float)
    cr = np.array([t.crown_radius for t in trees], dtype=float)
    if not (np.all(np.isfinite(base)) and np.all(th > 0) and np.all(tr > 0) and np.all(cr > 0)):
        raise ValueError("trees: base must be finite and trunk height/radius, crown radius positive")
    cz = base[:, 2] + th + TREE_CROWN_LIFT * cr
    crown = np.column_stack([base[:, :2], cz])
    rng = np.random.default_rng([seed, 0x74726565])
    d = rng.normal(size=(n, n_blobs, 3))
    d[:, :, 2] = np.abs(d[:, :, 2]) * 0.6
    d[:, 0] = [0.0, 0.0, -0.15]
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    dist = rng.uniform(0.45, 0.72, (n, n_blobs))
    dist[:, 0] = 0.05
    blob_c = crown[:, None, :] + d * (dist * cr[:, None])[..., None]
    blob_r = cr[:, None] * rng.uniform(0.28, 0.42, (n, n_blobs))
    blob_r[:, 0] = 0.78 * cr
    lo = np.column_stack([base[:, :2] - cr[:, None], base[:, 2]])
    hi = np.column_stack([base[:, :2] + cr[:, None], cz + cr])
    center = 0.5 * (lo + hi)
    size = hi - lo
    boxes = box_corners(center, size, np.zeros(n))
    trunk = np.column_stack([base, cz - 0.3 * cr])
    color = np.array([t.color for t in trees], dtype=np.float32).reshape(n, 3)
    tone = rng.uniform(0.8, 1.15, (n, n_blobs))
    tone[:, 0] = 0.75
    return TreeSet(boxes, trunk, tr, blob_c, blob_r, d, color, center,
                    0.5 * np.linalg.norm(size, axis=1) + 0.5, tone)


@dataclass
class LightSet:
    """Map traffic lights: ids (N,), housing boxes (N,8,3), front-face index (N,), face corners
    (N,4,3), lamp centres (N,3,3) R, Y, G, lamp axes (N,2,3) and radius (N,), facing (N,3),
    bounding spheres, housing normals (N,5,3) and lamp outlines (N,3,12,3)."""

    ids: np.ndarray
    boxes: np.ndarray
    front: np.ndarray
    face: np.ndarray
    lamps: np.ndarray
    lamp_axes: np.ndarray
    lamp_r: np.ndarray
    facing: np.ndarray
    center: np.ndarray
    radius: np.ndarray
    normals: np.ndarray   # (N,5,3) housing face normals
    rings: np.ndarray     # (N,3,12,3) lamp outlines (world)


def light_set(hd: HdMap, depth: float = 0.3) -> LightSet:
    """Arrays of the map's traffic lights: a housing ``depth`` m deep behind each front face."""
    lights = [hd.traffic_lights[k] for k in sorted(hd.traffic_lights)]
    n = len(lights)
    if n == 0:
        z = np.zeros((0, 3))
        return LightSet(np.zeros(0, int), np.zeros((0, 8, 3)), np.zeros(0, int), np.zeros((0, 4, 3)),
                         np.zeros((0, 3, 3)), np.zeros((0, 2, 3)), np.zeros(0), z, z, np.zeros(0),
                         np.zeros((0, 5, 3)), np.zeros((0, 3, 12, 3)))
    face = np.stack([t.corners() for t in lights])
    facing = np.stack([t.facing for t in lights])
    a, b = face[:, 0], face[:, 1]
    d = b - a
    width = np.linalg.norm(d[:, :2], axis=1)
    height = np.array([t.height for t in lights])
    yaw = np.arctan2(d[:, 1], d[:, 0])
    ctr = np.stack([t.center for t in lights]) - facing * depth / 2
    boxes = box_corners(ctr, np.column_stack([np.maximum(width, 0.05), np.full(n, depth), height]), yaw)
    normals = face_normals(boxes)[:, :4]
    front = np.argmax(np.einsum("nfk,nk->nf", normals, facing), axis=1)
    # lamps: R, Y, G from top to bottom (or left to right for a wide housing)
    dn = d / np.maximum(width, 1e-9)[:, None]
    up = np.array([0.0, 0.0, 1.0])
    fc = face.mean(axis=1) + facing * 0.015
    vertical = height >= width
    step = np.where(vertical, height / 3.0, width / 3.0)
    axis = np.where(vertical[:, None], -up[None], dn)
    offsets = np.array([-1.0, 0.0, 1.0])[None, :, None] * step[:, None, None]          # (N,3,1)
    lamps = fc[:, None, :] + axis[:, None, :] * offsets
    lamp_r = 0.36 * np.minimum(np.where(vertical, width, height), step)
    lamp_axes = np.stack([dn, np.broadcast_to(up, dn.shape)], axis=1)
    a = np.linspace(0, 2 * np.pi, 13)[:-1]
    ring = (np.cos(a)[None, :, None] * lamp_axes[:, None, 0]
            + np.sin(a)[None, :, None] * lamp_axes[:, None, 1])                          # (N,12,3)
    rings = lamps[:, :, None, :] + ring[:, None] * lamp_r[:, None, None, None]        # (N,3,12,3)
    return LightSet(np.array([t.id for t in lights]), boxes, front, face, lamps, lamp_axes,
                     lamp_r, facing, boxes.mean(axis=1),
                     0.5 * np.linalg.norm(boxes[:, 0] - boxes[:, 6], axis=1) + 0.3,
                     face_normals(boxes), rings)
