"""Camera renderer of the simulator: a :class:`World` and a vehicle pose in; an RGB frame, its
BDD100K drivable-area label and its traffic-light labels out. Pure numpy + OpenCV, one core.

How a frame is made:

1. Ground. Every pixel's ray (precomputed in the camera frame) meets the terrain: the tangent
   plane under the camera first, then Newton steps on a height/gradient raster. The colour comes
   from the mip atlas of top-down rasters (:mod:`.ground`), blended between the two levels that
   bracket the pixel's ground footprint, so far ground is smooth rather than aliased.
2. Objects. Boxes (buildings with rows of windows, cars with glass and wheels, poles, mast arms),
   trees (a trunk and a crown of overlapping discs), traffic-light housings with three lamps, and
   the frame's movers are drawn far to near into an object-id buffer. Two objects whose images
   overlap are ordered by a plane that separates them (a footprint edge normal or the vertical),
   which is exact for upright boxes that do not intersect; the pairs are then sorted
   topologically. Faces are clipped at the near plane before projection, so nothing behind the
   camera is ever drawn. Every id carries its sun-shaded colour and its plane (inverse depth is
   affine in the pixel coordinates), so that an object behind a hill crest loses to the ground
   pixel by pixel, and haze follows each pixel's own distance.
3. Labels. Road-lanelet outlines (the map's own lane borders) are clipped, projected and filled in
   the image: every road lanelet as *alternative*, then the direct ones on top. Pixels whose
   visible point is not road ground (sky, objects, sidewalk) become *background*. Label edges are
   therefore the projected lane borders themselves (OpenCV's fill rounds spans to whole pixels:
   within about half a pixel). Lanelets that fold over a hill crest in the image are filled by
   their visible triangles only.
4. Light and camera. Face shading by the sun, baked ground shadows scaled by the frame's shadow
   strength, haze with distance, a sky gradient, exposure and white balance, glowing lit lamps,
   linear motion blur and Gaussian sensor noise; JPEG in :func:`encode_jpeg`.

Deterministic: the same world, seed, pose and arguments give the same bytes.
"""

from __future__ import annotations

import hashlib
import heapq
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import PinholeCamera, as_matrix
from ..maps import HdMap
from ..perception.output import ALTERNATIVE, BACKGROUND, DIRECT
from .ground import (DEFAULT_SUN_AZIMUTH, DEFAULT_SUN_ELEVATION, TREE_CROWN_LIFT, GroundRasters,
                     build_ground_rasters, lanelet_bounds, lanelet_polygon, periodic_noise,
                     shadow_polygon_box,
                     sun_vector)
from .signals import SignalPlan
from .world import Box3d, World

LIGHT_COLORS = ("R", "Y", "G")
# Instance codes of :attr:`RenderedFrame.instance`: kind · INSTANCE_STRIDE + index.
KIND_BOX, KIND_TREE, KIND_LIGHT, KIND_MOVER = 0, 1, 2, 3
INSTANCE_STRIDE = 1 << 24

NEAR = 0.05            # m: near plane for objects (camera z)
GROUND_NEAR = 0.3      # m: near plane for road outlines (ground closer than this is never seen)
MAX_GROUND = 1500.0    # m: rays meeting the ground farther than this see the horizon haze
LIGHT_RANGE = 80.0     # m: lights farther than this get no label
MIN_LIGHT_PX = 3.0     # px: lights whose box is lower than this get no label
MAX_OCCLUDED = 0.9

_SHIFT = 3             # fixed-point bits of cv2 drawing coordinates
_ONE = float(1 << _SHIFT)
_FACES = np.array([[0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7], [4, 5, 6, 7]])


def instance_code(kind: int, index: int) -> int:
    """Code of object ``index`` of ``kind`` (KIND_BOX: world.boxes, KIND_TREE: world.trees,
    KIND_LIGHT: traffic-light id, KIND_MOVER: the frame's movers)."""
    return int(kind) * INSTANCE_STRIDE + int(index)


def decode_instance(code: int) -> tuple[int, int]:
    """(kind, index) of an instance code (code ≥ 0)."""
    return int(code) // INSTANCE_STRIDE, int(code) % INSTANCE_STRIDE


# ---------------------------------------------------------------------------------------------
# appearance


def kelvin_rgb(kelvin: float) -> np.ndarray:
    """(3,) RGB in 0..1 of a black body at ``kelvin`` (Tanner Helland's fit, 1000–40000 K)."""
    t = float(np.clip(kelvin, 1000.0, 40000.0)) / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = (99.4708025861 * np.log(t) - 161.1195681661 if t <= 66
         else 288.1221695283 * (t - 60) ** -0.0755148492)
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * np.log(t - 10) - 305.0447927307)
    return np.clip(np.array([r, g, b]), 1.0, 255.0) / 255.0


@dataclass(frozen=True)
class Appearance:
    """How one frame looks: light, atmosphere and camera.

    Attributes:
        sun_elevation, sun_azimuth: direction toward the sun (rad; azimuth from world x toward y).
            It shades faces; ground shadows stay those baked for the world's default sun.
        exposure: overall gain.
        color_temperature: of the light (K). White balance is set for 6500 K and corrects half of
            any difference: dusk stays warm, overcast slightly blue.
        sky_zenith, sky_horizon: RGB (0..255) of the sky overhead and at the horizon (= haze colour).
        haze: extinction (1/m): a point d metres away keeps exp(-haze · d) of its own colour.
        shadow_strength: share of direct sunlight, 0 (overcast, no shadows) … 1 (hard shadows).
        motion_blur_px: length of a linear blur (px); ``motion_blur_angle`` its direction
            (rad, 0 = along u).
        noise_sigma: Gaussian sensor noise (0..255 units).
        jpeg_quality: quality for :func:`encode_jpeg` (the renderer itself does not compress).
        name: ``day``, ``dusk``, ``overcast`` or any label.
    """

    sun_elevation: float = float(DEFAULT_SUN_ELEVATION)
    sun_azimuth: float = float(DEFAULT_SUN_AZIMUTH)
    exposure: float = 1.0
    color_temperature: float = 6500.0
    sky_zenith: tuple[float, float, float] = (92.0, 142.0, 212.0)
    sky_horizon: tuple[float, float, float] = (196.0, 210.0, 226.0)
    haze: float = 0.003
    shadow_strength: float = 0.65
    motion_blur_px: float = 0.0
    motion_blur_angle: float = 0.0
    noise_sigma: float = 2.0
    jpeg_quality: int = 90
    name: str = "day"

    def __post_init__(self) -> None:
        for name in ("sun_elevation", "sun_azimuth", "exposure", "color_temperature", "haze",
                     "shadow_strength", "motion_blur_px", "motion_blur_angle", "noise_sigma"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"appearance: {name} must be finite, got {getattr(self, name)}")
        if not 0.0 <= self.shadow_strength <= 1.0:
            raise ValueError(f"appearance: shadow_strength must be in [0, 1], got {self.shadow_strength}")
        if self.exposure <= 0 or self.haze < 0 or self.noise_sigma < 0 or self.motion_blur_px < 0:
            raise ValueError("appearance: exposure must be positive; haze, noise_sigma and "
                             "motion_blur_px must not be negative")
        if not 1 <= int(self.jpeg_quality) <= 100:
            raise ValueError(f"appearance: jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        for name in ("sky_zenith", "sky_horizon"):
            c = np.asarray(getattr(self, name), dtype=float)
            if c.shape != (3,) or not np.all(np.isfinite(c)):
                raise ValueError(f"appearance: {name} must be an RGB triple, got {getattr(self, name)}")

    @property
    def sun(self) -> np.ndarray:
        """(3,) unit vector toward the sun."""
        return sun_vector(self.sun_elevation, self.sun_azimuth)

    def white_balance(self) -> np.ndarray:
        """(3,) RGB gains of the light's colour after the camera's partial white balance."""
        g = kelvin_rgb(self.color_temperature) / kelvin_rgb(6500.0)
        g = np.sqrt(g)
        return g / g.mean()

    @classmethod
    def random(cls, rng: np.random.Generator) -> "Appearance":
        """A random look: sunny day (55 %), dusk (20 %) or overcast (25 %)."""
        kind = rng.choice(["day", "dusk", "overcast"], p=[0.55, 0.2, 0.25])
        blur = float(rng.uniform(0.5, 5.0)) if rng.random() < 0.3 else 0.0
        common = dict(sun_azimuth=float(rng.uniform(0, 2 * np.pi)), motion_blur_px=blur,
                      motion_blur_angle=float(rng.normal(0.0, 0.4)),
                      jpeg_quality=int(rng.integers(70, 96)), name=str(kind))
        if kind == "day":
            zen = np.array([rng.uniform(70, 110), rng.uniform(120, 155), rng.uniform(195, 235)])
            return cls(sun_elevation=float(np.radians(rng.uniform(25, 70))),
                       exposure=float(rng.uniform(0.88, 1.15)),
                       color_temperature=float(rng.uniform(5200, 7000)),
                       sky_zenith=tuple(zen), sky_horizon=tuple(np.minimum(zen + [105, 65, 15], 245)),
                       haze=float(rng.uniform(0.001, 0.005)),
                       shadow_strength=float(rng.uniform(0.5, 0.85)),
                       noise_sigma=float(rng.uniform(1.0, 4.0)), **common)
        if kind == "dusk":
            return cls(sun_elevation=float(np.radians(rng.uniform(2, 12))),
                       exposure=float(rng.uniform(0.6, 0.85)),
                       color_temperature=float(rng.uniform(2800, 4200)),
                       sky_zenith=(rng.uniform(50, 80), rng.uniform(65, 95), rng.uniform(120, 160)),
                       sky_horizon=(rng.uniform(215, 245), rng.uniform(140, 175), rng.uniform(90, 130)),
                       haze=float(rng.uniform(0.003, 0.009)),
                       shadow_strength=float(rng.uniform(0.3, 0.6)),
                       noise_sigma=float(rng.uniform(3.0, 7.0)), **common)
        grey = rng.uniform(165, 205)
        return cls(sun_elevation=float(np.radians(rng.uniform(30, 60))),
                   exposure=float(rng.uniform(0.85, 1.05)),
                   color_temperature=float(rng.uniform(6500, 8500)),
                   sky_zenith=(grey - 12, grey - 6, grey + 4), sky_horizon=(grey + 15, grey + 18, grey + 22),
                   haze=float(rng.uniform(0.004, 0.012)),
                   shadow_strength=float(rng.uniform(0.0, 0.15)),
                   noise_sigma=float(rng.uniform(2.0, 5.0)), **common)


def _lighting(app: Appearance) -> tuple[np.ndarray, float, float, float]:
    """Sun (3,), and the lighting model ``L(n) = (amb + dir · max(0, n·sun)) / norm``."""
    k = float(app.shadow_strength)
    amb = (1.0 - k) + 0.35 * k
    direct = 1.3 * k
    norm = amb + direct * 0.8
    return app.sun, amb, direct, norm


# ---------------------------------------------------------------------------------------------
# results


@dataclass(frozen=True)
class LightLabel:
    """One traffic light in a frame.

    Attributes:
        light_id: id of the map's traffic light.
        box: (4,) x1, y1, x2, y2 (px) of the housing's front face, clipped to the image.
        occluded: fraction of the (in-image) front face hidden by nearer objects or terrain.
        truncated: the face is cut by the image border.
        color: lit lamp, ``R``, ``Y`` or ``G``.
    """

    light_id: int
    box: np.ndarray
    occluded: float
    truncated: bool
    color: str


@dataclass(frozen=True)
class RenderedFrame:
    """A rendered camera frame.

    Attributes:
        image: (H,W,3) uint8 RGB after exposure, blur and noise (before JPEG).
        drivable: (H,W) uint8 BDD100K drivable area: 0 direct, 1 alternative, 2 background.
        lights: labels of the visible traffic lights, by increasing id.
        instance: (H,W) int32 code of the object seen in each pixel (:func:`decode_instance`),
            -1 for ground and sky.
    """

    image: np.ndarray
    drivable: np.ndarray
    lights: list[LightLabel]
    instance: np.ndarray | None = None


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    """JPEG bytes of an (H,W,3) uint8 RGB image."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"encode_jpeg: expected an (H,W,3) uint8 RGB image, got {img.dtype} {img.shape}")
    if not 1 <= int(quality) <= 100:
        raise ValueError(f"encode_jpeg: quality must be in 1..100, got {quality}")
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("encode_jpeg: OpenCV could not encode the image")
    return buf.tobytes()


# ---------------------------------------------------------------------------------------------
# geometry helpers (pure)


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


def _ray_box_entry(o: np.ndarray, d: np.ndarray, ctr: np.ndarray, u: np.ndarray, v: np.ndarray,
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
                ta = _ray_box_entry(cam, d, ctr[a], u[a], v[a], half(a), zlo[a], zhi[a])
                tb = _ray_box_entry(cam, d, ctr[b], u[b], v[b], half(b), zlo[b], zhi[b])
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
    return _topological(succ, indeg.tolist(), centre_d.tolist())


def _topological(succ: list[list[int]], indeg: list[int], dist: list[float]) -> np.ndarray:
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


# ---------------------------------------------------------------------------------------------
# static scene, prepared once


@dataclass
class _BoxSet:
    """Upright boxes as arrays: corners (N,8,3), normals (N,5,3), colour (N,3), kinds (N,)."""

    corners: np.ndarray
    normals: np.ndarray
    color: np.ndarray
    kinds: list
    center: np.ndarray
    radius: np.ndarray
    decals: list   # per box: {face: [(quads (K,4,3), rgb (3,), reflective: bool)]}


def _box_set(boxes: Sequence[Box3d], terrain, sink: bool, seed: int, decorate: bool = True) -> _BoxSet:
    """Arrays of ``boxes``; with ``sink`` buildings reach below the terrain under all their
    corners (on hills); decals (windows, car glass) seeded per box index."""
    n = len(boxes)
    if n == 0:
        z = np.zeros((0, 8, 3))
        return _BoxSet(z, np.zeros((0, 5, 3)), np.zeros((0, 3)), [], np.zeros((0, 3)), np.zeros(0), [])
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
    return _BoxSet(corners, face_normals(corners), color, kinds, center, radius, decals)


def _quad(a: np.ndarray, e: np.ndarray, s0, s1, z0, z1) -> np.ndarray:
    """(K,4,3) quads on a vertical face from bottom corner ``a`` along edge ``e`` (3,)."""
    s0, s1, z0, z1 = (np.atleast_1d(np.asarray(x, dtype=float)) for x in (s0, s1, z0, z1))
    out = np.empty((len(s0), 4, 3))
    for k, (s, z) in enumerate(((s0, z0), (s1, z0), (s1, z1), (s0, z1))):
        out[:, k, :2] = a[:2] + s[:, None] * e[:2]
        out[:, k, 2] = z
    return out


def box_decals(corners: np.ndarray, kind: str, terrain, rng: np.random.Generator) -> dict:
    """Flat details on the side faces of a box: building windows; car glass and wheels.

    Returns ``{face: [(quads (K,4,3), rgb (3,), reflective)]}`` in world coordinates, slightly in
    front of the face. Faces 0..3 are the sides of :data:`_FACES`.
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
            q = _quad(a + nrm * 0.03, e, S - hw, S + hw, Z, Z + win_h)
            if shop and Z.min() < zg + 1.5:     # ground floor: wide shop windows
                g = Z < zg + 1.5
                q[g] = _quad(a + nrm * 0.03, e, S[g] - 0.42 * spacing / L, S[g] + 0.42 * spacing / L,
                             zg + 0.4, zg + 2.6)
            bright = rng.random(len(q)) < 0.35
            lst = []
            if (~bright).any():
                lst.append((q[~bright], glass, True))
            if bright.any():
                lst.append((q[bright], glass * 1.9 + 25, True))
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
                lst.append((_quad(a2, e, 0.18, 0.82, zb + 0.58 * H, zb + 0.9 * H),
                            np.array([28.0, 33.0, 40.0]), True))
                lst.append((_quad(a2, e, [0.12, 0.7], [0.3, 0.88], zb, zb + 0.3 * H),
                            np.array([16.0, 16.0, 16.0]), False))
            else:             # front (1) and back (3): wind screen, head or tail lights
                lst.append((_quad(a2, e, 0.1, 0.9, zb + 0.58 * H, zb + 0.9 * H),
                            np.array([28.0, 33.0, 40.0]), True))
                lamp = np.array([225.0, 225.0, 210.0]) if f == 1 else np.array([150.0, 18.0, 16.0])
                lamps = _quad(a2, e, [0.06, 0.78], [0.22, 0.94], zb + 0.4 * H, zb + 0.52 * H)
                lst.append((lamps, lamp, False))
            out[f] = lst
    return out


@dataclass
class _TreeSet:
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


def _tree_set(trees, seed: int, n_blobs: int = 12) -> _TreeSet:
    """Arrays of ``trees``: each crown a large core disc and ``n_blobs - 1`` smaller ones around
    it (seeded), for a leafy outline."""
    n = len(trees)
    if n == 0:
        return _TreeSet(np.zeros((0, 8, 3)), np.zeros((0, 4)), np.zeros(0), np.zeros((0, n_blobs, 3)),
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
    return _TreeSet(boxes, trunk, tr, blob_c, blob_r, d, color, center,
                    0.5 * np.linalg.norm(size, axis=1) + 0.5, tone)


@dataclass
class _LightSet:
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


def _light_set(hd: HdMap, depth: float = 0.3) -> _LightSet:
    """Arrays of the map's traffic lights: a housing ``depth`` m deep behind each front face."""
    lights = [hd.traffic_lights[k] for k in sorted(hd.traffic_lights)]
    n = len(lights)
    if n == 0:
        z = np.zeros((0, 3))
        return _LightSet(np.zeros(0, int), np.zeros((0, 8, 3)), np.zeros(0, int), np.zeros((0, 4, 3)),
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
    return _LightSet(np.array([t.id for t in lights]), boxes, front, face, lamps, lamp_axes,
                     lamp_r, facing, boxes.mean(axis=1),
                     0.5 * np.linalg.norm(boxes[:, 0] - boxes[:, 6], axis=1) + 0.3,
                     face_normals(boxes), rings)


# ---------------------------------------------------------------------------------------------
# the per-frame object canvas


class _Canvas:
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
        self.n = 1

    def alloc(self, colors: np.ndarray, planes: np.ndarray, inst) -> np.ndarray:
        """Ids (n,) for n primitives with colours (n,3), planes (n,3), instance codes (n,);
        0 (draw nothing) once the buffer is full."""
        n = len(colors)
        if self.n + n > self.CAP:
            return np.zeros(n, dtype=np.int64)
        out = np.arange(self.n, self.n + n)
        self.colors[out] = colors
        self.planes[out] = planes
        self.inst[out] = inst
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
        cv2.fillConvexPoly(self.ids, np.round(uv * _ONE).astype(np.int32), oid, cv2.LINE_8, _SHIFT)
        return True

    def run(self, cmds: list) -> None:
        """Execute draw commands: (0, pts (K,2) int, id) convex polygon; (1, [pts], id) polygons;
        (2, (u, v), r, id) disc (fixed point); (3, Pc (K,3), id) polygon clipped at the near plane."""
        ids = self.ids
        for c in cmds:
            op = c[0]
            if op == 0:
                cv2.fillConvexPoly(ids, c[1], c[2], cv2.LINE_8, _SHIFT)
            elif op == 1:
                cv2.fillPoly(ids, c[1], c[2], cv2.LINE_8, _SHIFT)
            elif op == 2:
                cv2.circle(ids, c[1], c[2], c[3], -1, cv2.LINE_8, _SHIFT)
            else:
                self.convex(c[1], c[2])

    def luts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.colors[:self.n], self.planes[:self.n], self.inst[:self.n]


# ---------------------------------------------------------------------------------------------
# the renderer


@dataclass
class _Frame:
    """Per-frame camera quantities and light."""

    R: np.ndarray        # (3,3) R_world_camera
    c: np.ndarray        # (3,) camera centre (world)
    sun: np.ndarray
    amb: float
    direct: float
    norm: float

    def to_cam(self, P: np.ndarray) -> np.ndarray:
        """World points (...,3) → camera frame."""
        return (P - self.c) @ self.R

    def shade(self, n: np.ndarray) -> np.ndarray:
        """(...,) light factor of surfaces with world normals n (...,3)."""
        return (self.amb + self.direct * np.maximum(n @ self.sun, 0.0)) / self.norm


_LAMP_LIT = {"R": np.array([255.0, 62.0, 40.0]) * 1.35, "Y": np.array([255.0, 196.0, 40.0]) * 1.3,
             "G": np.array([60.0, 255.0, 150.0]) * 1.3}
_LAMP_OFF = {"R": np.array([58.0, 22.0, 20.0]), "Y": np.array([56.0, 48.0, 18.0]),
             "G": np.array([16.0, 46.0, 32.0])}
_TRUNK = np.array([92.0, 70.0, 52.0])
_LOW = 4              # px: ground rays are solved on a grid this much coarser, then upsampled
_MARCH_FROM = 30.0    # m: coarse rays meeting the tangent plane farther than this are marched
_MARCH_STEPS = 22     # geometric samples from 1 m to MAX_GROUND
_DETAIL_M = 0.025     # m: texel of the near-field grain
_DETAIL_PX = 512      # px: its period
_GRAIN = 0.07         # its amplitude (relative brightness, one sigma)
_LANE_RANGE = 500.0   # m: road lanelets farther than this are not labelled


class Renderer:
    """Renders frames of one world through one camera.

    Args:
        world: the world (map, terrain, ground, markings, curbs, boxes, trees).
        camera: the camera; its image size is the frame size.
        ground_resolution: metres per pixel of the finest top-down raster.
        seed: seed of textures, facades, tree crowns, default light states and of each frame's
            noise when ``render`` gets no ``rng``.
        max_distance: objects farther than this (m) are not drawn.
    """

    def __init__(self, world: World, camera: PinholeCamera, *, ground_resolution: float = 0.1,
                 seed: int = 0, max_distance: float = 300.0):
        if not isinstance(world, World):
            raise ValueError(f"world must be a sparseloc.sim.World, got {type(world).__name__}")
        if not isinstance(camera, PinholeCamera):
            raise ValueError(f"camera must be a PinholeCamera, got {type(camera).__name__}")
        W, H = camera.width, camera.height
        K = camera.K
        if not (-0.5 <= K[0, 2] <= W - 0.5 and -0.5 <= K[1, 2] <= H - 0.5):
            raise ValueError(f"camera: principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) lies outside "
                             f"its {W}x{H} image: intrinsics and image size do not match")
        if W >= 32767 or H >= 32767 or W < _LOW or H < _LOW:
            raise ValueError(f"camera: image size {W}x{H} cannot be rendered")
        Tvc = camera.T_vehicle_camera.matrix()
        if not np.all(np.isfinite(Tvc)):
            raise ValueError("camera: T_vehicle_camera is not finite")
        if not (np.isfinite(max_distance) and max_distance > 0):
            raise ValueError(f"max_distance must be positive, got {max_distance}")
        self.world, self.camera, self.seed = world, camera, int(seed)
        self.max_distance = float(max_distance)
        self.ground: GroundRasters = build_ground_rasters(world, ground_resolution, self.seed)
        self.H, self.W = H, W
        self._K = K
        self._Kinv = np.linalg.inv(K)
        self._f = float(np.sqrt(K[0, 0] * K[1, 1]))
        self._Tvc = Tvc
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        rays = np.stack([u.ravel(), v.ravel(), np.ones(H * W)], axis=1) @ self._Kinv.T
        self._rays = rays.astype(np.float32)                        # (N,3) camera frame, z = 1
        self._ray_norm = np.linalg.norm(rays, axis=1).astype(np.float32)
        self._u = u.ravel().astype(np.float32)
        self._v = v.ravel().astype(np.float32)
        # coarse ray grid: sample centres of _LOW×_LOW blocks (what cv2.resize assumes)
        hl, wl = -(-H // _LOW), -(-W // _LOW)
        ul, vl = np.meshgrid((np.arange(wl) + 0.5) * (W / wl) - 0.5, (np.arange(hl) + 0.5) * (H / hl) - 0.5)
        self._low_shape = (hl, wl)
        self._rays_low = (np.stack([ul.ravel(), vl.ravel(), np.ones(hl * wl)], axis=1)
                          @ self._Kinv.T).astype(np.float32)
        corners = np.array([[-0.5, -0.5, 1], [W - 0.5, -0.5, 1], [W - 0.5, H - 0.5, 1], [-0.5, H - 0.5, 1]])
        cr = corners @ self._Kinv.T
        planes = np.cross(cr, np.roll(cr, -1, axis=0))               # inward for this winding
        self._frustum = planes / np.linalg.norm(planes, axis=1, keepdims=True)
        rng = np.random.default_rng([self.seed, 0x6E6F697A])
        self._noise = rng.standard_normal((H + 32, W + 32, 3)).astype(np.float32)
        # near-field grain: a periodic texture of _DETAIL_M texels, for ground magnified beyond
        # the rasters' resolution
        self._detail = np.clip(128 + 40 * periodic_noise(rng, _DETAIL_PX, 0.7), 0, 255).astype(np.uint8)
        self._height = np.ascontiguousarray(self.ground.terrain[..., 0])
        self._h_max = float(self._height.max()) + 0.5
        # largest terrain curvature (1/m), from the raster's second differences
        step = self.ground.terrain_grid.resolution
        hh = self._height.astype(np.float64)
        kap = 0.0
        if min(hh.shape) >= 3:
            kap = max(float(np.abs(np.diff(hh, 2, axis=0)).max()),
                      float(np.abs(np.diff(hh, 2, axis=1)).max()),
                      2 * float(np.abs(np.diff(np.diff(hh, axis=0), axis=1)).max())) / step**2
        self._kappa = np.float32(max(kap * 1.5, 1e-6))
        self._t_scale = np.float32(1.0 / self.ground.terrain_grid.resolution)
        self._march_t = np.geomspace(1.0, MAX_GROUND, _MARCH_STEPS).astype(np.float32)
        self._boxes = _box_set(world.boxes, world.terrain, not self.ground.flat, self.seed)
        self._trees = _tree_set(world.trees, self.seed)
        self._lights = _light_set(world.map)
        self._light_index = {int(t): i for i, t in enumerate(self._lights.ids)}
        # road-lanelet outlines for the drivable label: the map's own geometry, all points in
        # one array so that a frame transforms them at once
        roads = world.map.road_lanelets
        polys = [lanelet_polygon(world.map, ll) for ll in roads]
        self._lane_zip = [zipper(*lanelet_bounds(world.map, ll)) for ll in roads]
        self._lane_ids = np.array([ll.id for ll in roads], dtype=np.int64)
        self._lane_pts = np.concatenate(polys) if polys else np.zeros((0, 3))
        self._lane_off = np.cumsum([0] + [len(p) for p in polys])
        lo = np.array([p.min(axis=0) for p in polys]) if polys else np.zeros((0, 3))
        hi = np.array([p.max(axis=0) for p in polys]) if polys else np.zeros((0, 3))
        self._lane_box = np.stack([np.stack([np.where(m & 1, hi[:, 0], lo[:, 0]),
                                             np.where(m & 2, hi[:, 1], lo[:, 1]),
                                             np.where(m & 4, hi[:, 2], lo[:, 2])], axis=1)
                                   for m in range(8)], axis=1) if polys else np.zeros((0, 8, 3))
        # default lamps: the seeded signal plan at t = 0 (approaches of an intersection
        # alternate); lights of no rule draw a seeded state
        self._default_states = {}
        for tid in self._lights.ids:
            r = np.random.default_rng([self.seed, 0x6C6974, int(tid)])
            self._default_states[int(tid)] = str(r.choice(["G", "Y", "R"], p=[0.45, 0.1, 0.45]))
        self._default_states.update(SignalPlan(world.map, seed=self.seed).light_states(0.0))

    # -- inputs ---------------------------------------------------------------------------

    def default_light_states(self) -> dict[int, str]:
        """Lit lamp of each light when ``render`` gets no ``light_states`` (seeded)."""
        return dict(self._default_states)

    def _pose(self, T) -> np.ndarray:
        try:
            M = np.array(as_matrix(T), dtype=float)
        except (TypeError, ValueError) as e:
            raise ValueError(f"T_world_vehicle: {e}") from None
        if M.shape != (4, 4):
            raise ValueError(f"T_world_vehicle must be a single 4x4 pose, got shape {M.shape}")
        if not np.all(np.isfinite(M)):
            raise ValueError("T_world_vehicle is not finite (NaN or inf)")
        R = M[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) <= 0:
            raise ValueError("T_world_vehicle: rotation part is not a rotation matrix")
        return M

    def _states(self, light_states: Mapping[int, str] | None) -> dict[int, str]:
        states = dict(self._default_states)
        if light_states is None:
            return states
        for k, s in light_states.items():
            if int(k) not in self._light_index:
                raise ValueError(f"light_states: {k} is not a traffic light of the map")
            if s not in LIGHT_COLORS:
                raise ValueError(f"light_states: light {k} has state {s!r}, expected one of {LIGHT_COLORS}")
            states[int(k)] = s
        return states

    def _frame_rng(self, M: np.ndarray) -> np.random.Generator:
        h = hashlib.blake2b(M.tobytes(), digest_size=8).digest()
        return np.random.default_rng([self.seed, *np.frombuffer(h, dtype=np.uint32).tolist()])

    # -- ground ---------------------------------------------------------------------------

    def _terrain_at(self, X: np.ndarray, Y: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """(n,3) terrain raster (height, dz/dx, dz/dy) at world points X, Y (n,)."""
        g = self.ground.terrain_grid
        mx = ((X - np.float32(g.x0)) * np.float32(1.0 / g.resolution)).reshape(shape)
        my = ((Y - np.float32(g.y0)) * np.float32(1.0 / g.resolution)).reshape(shape)
        out = cv2.remap(self.ground.terrain, mx.astype(np.float32), my.astype(np.float32),
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(-1, 3)

    def _intersect(self, fr: _Frame, D: np.ndarray) -> tuple[np.ndarray, ...]:
        """Ground point of every ray: camera depth t (N,) (MAX_GROUND where none) and hit (N,);
        on the coarse ray grid: t (n,), the world rays (n,3) and the sine of their angle with the
        ground (n,).

        The tangent plane of the terrain under the camera is intersected exactly at full
        resolution; Newton steps on the terrain raster run on the coarse ray grid and their
        correction of the inverse depth (smooth, even toward the horizon) is upsampled.
        """
        cx, cy, cz = (float(v) for v in fr.c)
        terrain = self.world.terrain
        if self.ground.flat:
            h0, gx0, gy0 = float(self.ground.base), 0.0, 0.0
        else:
            h0 = float(terrain.height(cx, cy))
            gx0, gy0 = (float(g) for g in terrain.gradient(cx, cy))
        hc = min(h0 - cz, -1e-3)         # < 0: the camera is above the ground
        inv_hc = np.float32(1.0 / hc)
        far = np.float32(1.0 / MAX_GROUND)

        def plane_inv_t(Dm):            # inverse depth of the tangent plane along rays (n,3)
            return (Dm[:, 2] - np.float32(gx0) * Dm[:, 0] - np.float32(gy0) * Dm[:, 1]) * inv_hc

        def depth(inv):
            return np.where(inv > far, 1.0 / np.maximum(inv, far), np.float32(MAX_GROUND)).astype(np.float32)

        inv = plane_inv_t(D)
        Dl = self._rays_low @ fr.R.T.astype(np.float32)
        inv_l = plane_inv_t(Dl)
        if self.ground.flat:
            return depth(inv), inv > far, depth(inv_l), Dl, -Dl[:, 2] / np.linalg.norm(Dl, axis=1)
        shape = self._low_shape
        t = depth(inv_l)
        ok_l = inv_l > far
        sin_l = np.full(len(t), 1e-4, np.float32)
        on = np.flatnonzero(ok_l)
        if len(on):
            t[on], ok_l[on], sin_l[on] = self._newton(fr, Dl[on], t[on], ok_l[on])
        # rays that miss the tangent plane, meet it far away or do not converge may meet a hill
        # first: march them at geometric steps, take the first crossing and refine it
        # (a ray that climbs at angle a above the tangent plane meets terrain of curvature at
        # most k no nearer than 2a/k, and none once it is above the highest terrain)
        n_l = np.linalg.norm(Dl, axis=1)
        climb = (Dl[:, 2] - np.float32(gx0) * Dl[:, 0] - np.float32(gy0) * Dl[:, 1]) / n_l
        reach = np.where(Dl[:, 2] > 0, (self._h_max - cz) / np.maximum(Dl[:, 2], np.float32(1e-6)) * n_l,
                         np.float32(MAX_GROUND))
        can = (climb <= 0) | (2.0 * climb / self._kappa < np.minimum(reach, MAX_GROUND))
        march = np.flatnonzero((~ok_l | (t > _MARCH_FROM)) & can)
        if len(march):
            Dm = Dl[march]
            ts = self._march_t
            mx = (cx - self.ground.terrain_grid.x0 + np.outer(Dm[:, 0], ts)) * self._t_scale
            my = (cy - self.ground.terrain_grid.y0 + np.outer(Dm[:, 1], ts)) * self._t_scale
            hs = cv2.remap(self._height, mx.astype(np.float32), my.astype(np.float32), cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
            f = cz + np.outer(Dm[:, 2], ts) - hs                         # (m,K) > 0: above ground
            below = f < 0
            k = np.argmax(below, axis=1)
            hit_m = below.any(axis=1) & (k > 0)
            r = np.arange(len(march))
            fa, fb = f[r, k - 1], f[r, k]
            ta, tb = ts[k - 1], ts[k]
            tm = (ta + (tb - ta) * fa / np.where(hit_m, fa - fb, 1.0)).astype(np.float32)
            tm, okm, sm = self._newton(fr, Dm, np.where(hit_m, tm, np.float32(MAX_GROUND)), hit_m)
            t[march] = tm
            ok_l[march] = okm
            sin_l[march] = sm
        corr_l = np.where(ok_l, 1.0 / t - inv_l, 0.0).astype(np.float32)
        up = cv2.resize(np.stack([corr_l.reshape(shape), ok_l.astype(np.float32).reshape(shape)], axis=2),
                        (self.W, self.H), interpolation=cv2.INTER_LINEAR).reshape(-1, 2)
        inv += up[:, 0]
        hit = (inv > far) & (up[:, 1] > 0.5)
        t_full = np.where(hit, np.float32(1.0) / np.maximum(inv, far), np.float32(MAX_GROUND))
        return (t_full, hit, np.where(ok_l, t, np.float32(MAX_GROUND)), Dl,
                np.where(ok_l, sin_l, np.float32(1e-4)))

    def _newton(self, fr: _Frame, Dm: np.ndarray, t: np.ndarray, ok: np.ndarray,
                steps: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Newton steps toward the terrain along rays Dm (n,3) from depths t (n,) where ``ok``.

        Returns the depths, whether they converged (residual below 0.2 m + 0.2 %), and the sine
        of the angle between each ray and the terrain there (for the mip level).
        """
        cx, cy, cz = (float(v) for v in fr.c)
        shape = (1, len(t))
        for _ in range(steps):
            s = self._terrain_at(cx + t * Dm[:, 0], cy + t * Dm[:, 1], shape)
            f = cz + t * Dm[:, 2] - s[:, 0]
            den = Dm[:, 2] - s[:, 1] * Dm[:, 0] - s[:, 2] * Dm[:, 1]
            good = ok & (den < -1e-6)
            step = np.where(good, f / np.where(good, den, -1.0), 0.0)
            t = np.clip(t - step, 0.5 * t, 2.0 * t).astype(np.float32)
        s = self._terrain_at(cx + t * Dm[:, 0], cy + t * Dm[:, 1], shape)
        f = cz + t * Dm[:, 2] - s[:, 0]
        den = Dm[:, 2] - s[:, 1] * Dm[:, 0] - s[:, 2] * Dm[:, 1]
        sin_g = -den / (np.linalg.norm(Dm, axis=1) * np.sqrt(1.0 + s[:, 1] ** 2 + s[:, 2] ** 2))
        return t, ok & (np.abs(f) < 0.2 + 0.002 * t) & (t < MAX_GROUND), sin_g.astype(np.float32)

    def _road_at(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """(n,) bool: level-0 raster coordinates X, Y (n,) lie in or next to a road lanelet."""
        g, tg = self.ground.grid, self.ground.terrain_grid
        k = np.float32(g.resolution / tg.resolution)
        mx = (X * k + np.float32((g.x0 - tg.x0) / tg.resolution)).reshape(-1, self.W)
        my = (Y * k + np.float32((g.y0 - tg.y0) / tg.resolution)).reshape(-1, self.W)
        return cv2.remap(self.ground.road, mx, my, cv2.INTER_NEAREST,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0).ravel() > 0

    def _ground_color(self, fr: _Frame, D: np.ndarray, t: np.ndarray, t_low: np.ndarray,
                      D_low: np.ndarray, sin_low: np.ndarray, rows: tuple[int, int]
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ground at each ray's point of image rows ``rows`` (r0, r1), elsewhere nothing:
        (N,4) uint8 RGBA (A = shadow), trilinear in the mips; (N,) float32 grain factor
        (near-field detail); (N,) whether the point is road.

        The mip level follows the pixel's footprint on the ground (distance / focal length,
        stretched by the grazing angle to the power 1/2); it is smooth, so it is computed on the
        coarse ray grid (``t_low``, ``D_low``, ``sin_low``) and upsampled.
        """
        g = self.ground
        res = g.grid.resolution
        H, W = self.H, self.W
        rgba = np.zeros((H * W, 4), np.uint8)
        grain = np.ones(H * W, np.float32)
        road = np.zeros(H * W, dtype=bool)
        r0, r1 = rows
        if r1 <= r0:
            return rgba, grain, road
        band = slice(r0 * W, r1 * W)
        hb = r1 - r0
        k = np.float32(1.0 / res)
        Db, tb = D[band], t[band]
        X = np.clip((np.float32(fr.c[0] - g.grid.x0) + tb * Db[:, 0]) * k, 0, g.grid.cols - 1)
        Y = np.clip((np.float32(fr.c[1] - g.grid.y0) + tb * Db[:, 1]) * k, 0, g.grid.rows - 1)
        n_low = np.linalg.norm(D_low, axis=1)
        sin_t = np.maximum(sin_low, np.float32(1e-4))
        L_low = (np.log2(t_low * n_low * np.float32(1.0 / (self._f * res)))
                 - np.float32(0.5) * np.log2(sin_t))
        L = cv2.resize(L_low.astype(np.float32).reshape(self._low_shape), (W, H),
                       interpolation=cv2.INTER_LINEAR)[r0:r1].ravel()
        # grain where level 0 is magnified (L < 0), fading out by L = 0; only rows that have any
        near = np.flatnonzero((L.reshape(hb, W) < 0.0).any(axis=1))
        if len(near):
            a, b = int(near[0]) * W, (int(near[-1]) + 1) * W
            kd, p, ip = np.float32(res / _DETAIL_M), np.float32(_DETAIL_PX), np.float32(1.0 / _DETAIL_PX)
            dx, dy = X[a:b] * kd, Y[a:b] * kd
            dx = (dx - np.floor(dx * ip) * p).reshape(-1, W)      # np.mod is 10x slower
            dy = (dy - np.floor(dy * ip) * p).reshape(-1, W)
            det = cv2.remap(self._detail, dx, dy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP).ravel()
            wd = np.clip(-L[a:b], 0.0, 1.0) * np.float32(_GRAIN / 40.0)
            grain[r0 * W + a:r0 * W + b] += (det.astype(np.float32) - np.float32(128.0)) * wd
        nl = len(g.levels)
        L = np.clip(L, 0.0, nl - 1.001)
        l0 = L.astype(np.int32)
        frac = (L - l0.astype(np.float32)).reshape(hb, W)
        scale = (0.5 ** np.arange(nl + 1)).astype(np.float32)
        ox = np.append(g.levels[:, 0], 0).astype(np.float32)
        oy = np.append(g.levels[:, 1], 0).astype(np.float32)
        out = []
        for lv in (l0, l0 + 1):
            s = np.take(scale, lv)
            mx = (X * s + np.take(ox, lv)).reshape(hb, W)
            my = (Y * s + np.take(oy, lv)).reshape(hb, W)
            out.append(cv2.remap(g.atlas, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))
        rgba[band] = cv2.blendLinear(out[0], out[1], 1.0 - frac, frac).reshape(-1, 4)
        road[band] = self._road_at(X, Y)
        return rgba, grain, road

    @staticmethod
    def _sky_lut(app: Appearance) -> np.ndarray:
        """(1025,3) float32 sky colour by elevation sine bin (-1..1), last row 0 (no sky)."""
        zen, hor = np.asarray(app.sky_zenith, np.float32), np.asarray(app.sky_horizon, np.float32)
        w = np.clip(np.linspace(-1, 1, 1024), 0, 1) ** 0.55
        rows = hor[None] + w[:, None] * (zen - hor)[None]
        return np.concatenate([rows, np.zeros((1, 3))]).astype(np.float32)

    def _sky_index(self, D: np.ndarray, sky: np.ndarray) -> np.ndarray:
        """(N,) row of :meth:`_sky_lut` for each ray (1024 where the ray sees no sky)."""
        e = D[:, 2] / self._ray_norm
        return np.where(sky, np.clip(((e + 1) * 511.5).astype(np.int32), 0, 1023), 1024)

    def _sun_glow(self, app: Appearance, D: np.ndarray, sky: np.ndarray,
                  view_axis: np.ndarray) -> np.ndarray | None:
        """(N,) float32 glow of the sun in the sky pixels, or None when the sun is out of view."""
        half_fov = np.arctan(0.5 * np.hypot(self.W, self.H) / self._f)
        if app.sun_elevation < -0.05 or float(view_axis @ app.sun) < np.cos(half_fov + 0.5):
            return None
        cosang = (D @ app.sun.astype(np.float32)) / self._ray_norm
        glow = np.exp((cosang - 1.0) * 60.0) * 90.0 + np.exp((cosang - 1.0) * 1500.0) * 255.0
        return (glow * sky).astype(np.float32)

    # -- objects --------------------------------------------------------------------------

    def _cull(self, fr: _Frame, center: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """Indices of bounding spheres (N,3)/(N,) inside the view frustum and range."""
        if not len(center):
            return np.zeros(0, dtype=int)
        d = np.linalg.norm(center[:, :2] - fr.c[:2], axis=1)
        pc = fr.to_cam(center)
        ok = (d < self.max_distance + radius) & (pc[:, 2] > NEAR - radius)
        ok &= np.all(pc @ self._frustum.T > -radius[:, None], axis=1)
        return np.flatnonzero(ok)

    def _pixel_ray(self, fr: _Frame):
        """Function of pixels (P,2) → world ray directions (P,3) of this frame."""
        def ray(px: np.ndarray) -> np.ndarray:
            return np.column_stack([px, np.ones(len(px))]) @ self._Kinv.T @ fr.R.T
        return ray

    def _draw_objects(self, fr: _Frame, movers: _BoxSet, states: dict,
                      canvas: _Canvas) -> dict[int, list[int]]:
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

    def _face_planes(self, fr: _Frame, N: np.ndarray, Pc: np.ndarray):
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
        vis = np.einsum("bfk,bfk->bf", N, fr.c - Pw[:, _FACES[:, 0]]) > 1e-6
        shade = fr.shade(N)                                             # (B,5)
        planes, ok = self._face_planes(fr, N, Pc[:, _FACES[:, 0]])
        vis &= ok
        colors = col[:, None, :] * shade[..., None]
        kind_names = [bs.kinds[i] if s else movers.kinds[i] for s, i in zip(static.tolist(), idx.tolist())]
        colors[np.array([k == "building" for k in kind_names]), 4] *= 0.8   # darker roofs
        inst = np.where(static, KIND_BOX, KIND_MOVER) * INSTANCE_STRIDE + idx
        vb, vf = np.nonzero(vis)
        fid = np.zeros((len(sel), 5), dtype=np.int64)
        fid[vb, vf] = canvas.alloc(colors[vb, vf], planes[vb, vf], inst[vb])
        face_front = front[sel][:, _FACES].all(axis=2)
        face_pts = np.ascontiguousarray(np.round(uv[sel][:, _FACES] * _ONE), dtype=np.int32)
        # decals of the visible faces: transformed, projected and given ids at once
        groups, quads = [], []
        for j, f in zip(vb.tolist(), vf.tolist()):
            dec = (bs if static[j] else movers).decals[idx[j]]
            for q, rgb, reflective in dec.get(f, ()):
                groups.append((j, f, len(q), rgb, reflective))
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
            pts = np.ascontiguousarray(np.round(np.clip(puv, -1e6, 1e6) * _ONE), dtype=np.int32)
            off = np.cumsum([0] + [g[2] for g in groups])
            gj = np.array([g[0] for g in groups])
            gf = np.array([g[1] for g in groups])
            gs = shade[gj, gf]
            grgb = np.array([g[3] for g in groups]) * np.where([g[4] for g in groups], gs ** 0.3, gs)[:, None]
            gid = canvas.alloc(grgb, planes[gj, gf], inst[gj]).tolist()
            n_ok = np.add.reduceat(ok, off[:-1]).tolist()
            off = off.tolist()
            for gi, (j, f, _, _, _) in enumerate(groups):
                if n_ok[gi]:
                    a, b = off[gi], off[gi + 1]
                    dec_cmds.setdefault((j, f), []).append((1, list(pts[a:b][ok[a:b]]), gid[gi]))
        pos = sel.tolist()
        for j, f in zip(vb.tolist(), vf.tolist()):
            c = cmds[pos[j]]
            if face_front[j, f]:
                c.append((0, face_pts[j, f], int(fid[j, f])))
            else:
                c.append((3, Pc[j, _FACES[f]], int(fid[j, f])))
            c.extend(dec_cmds.get((j, f), ()))

    def _tree_commands(self, fr: _Frame, canvas: _Canvas, kinds, index, cmds) -> None:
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
            trunk_c[..., 2:] > NEAR, trunk_c, 1.0).reshape(-1, 3)), -1e6, 1e6) * _ONE).reshape(-1, 4, 2),
            dtype=np.int32)
        tz = fr.to_cam(np.column_stack([x, y, 0.5 * (z0 + z1)]))[:, 2]
        n_view = np.column_stack([-view / nv[:, None], np.zeros(n)])
        inst = KIND_TREE * INSTANCE_STRIDE + idx
        fronto = lambda z: np.column_stack([np.zeros((len(z), 2)), 1.0 / np.maximum(z, NEAR)])  # noqa: E731
        tid = canvas.alloc(_TRUNK[None] * fr.shade(n_view)[:, None], fronto(tz), inst)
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
        cu = np.round(np.clip(buv, -1e6, 1e6) * _ONE).astype(np.int64)
        rad = np.maximum(np.round(np.minimum(rpx, 1e5) * _ONE), 1).astype(np.int64)
        order = np.argsort(-Bc[:, :, 2], axis=1)
        for j, k in enumerate(sel.tolist()):
            c = cmds[k]
            c.append((0, t_pts[j], int(tid[j])) if t_front[j] else (3, trunk_c[j], int(tid[j])))
            for bb in order[j].tolist():
                if ok[j, bb]:
                    c.append((2, (int(cu[j, bb, 0]), int(cu[j, bb, 1])), int(rad[j, bb]), int(bid[j, bb])))

    def _light_commands(self, fr: _Frame, canvas: _Canvas, kinds, index, states,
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
        vis = np.einsum("bfk,bfk->bf", N, fr.c - Pw[:, _FACES[:, 0]]) > 1e-6
        planes, ok = self._face_planes(fr, N, Pc[:, _FACES[:, 0]])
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
            Rc[..., 2:] > NEAR, Rc, 1.0).reshape(-1, 3)), -1e6, 1e6) * _ONE).reshape(n, 3, 12, 2),
            dtype=np.int32)
        fplane = planes[np.arange(n), ls.front[idx]]
        fshade = np.maximum(shade[np.arange(n), ls.front[idx]], 0.6)
        lamp_col = np.array([[(_LAMP_LIT if name == states[int(ls.ids[i])] else _LAMP_OFF)[name]
                              * (1.0 if name == states[int(ls.ids[i])] else fshade[j])
                              for name in LIGHT_COLORS] for j, i in enumerate(idx.tolist())])
        lid = canvas.alloc(lamp_col.reshape(-1, 3), np.repeat(fplane, 3, axis=0),
                           np.repeat(inst, 3)).reshape(n, 3)
        fr_face = ls.front[idx]
        last = np.lexsort((vf == fr_face[vb], vb))       # per light, its front face last
        for j, f in zip(vb[last].tolist(), vf[last].tolist()):
            c = cmds[int(sel[j])]
            face = Pc[j, _FACES[f]]
            if (face[:, 2] > NEAR).all():
                c.append((0, np.ascontiguousarray(np.round(project(self._K, face) * _ONE), dtype=np.int32),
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

    # -- labels ---------------------------------------------------------------------------

    def _drivable_fill(self, fr: _Frame, direct: set[int], t_img: np.ndarray | None) -> np.ndarray:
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
        ok = (d < _LANE_RANGE + radius) & (Bc[:, :, 2] > GROUND_NEAR).any(axis=1)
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
            pts = np.round(np.clip(p, -1e6, 1e6) * _ONE).astype(np.int32)
            if convex:
                cv2.fillConvexPoly(out, pts, value, cv2.LINE_8, _SHIFT)
            else:
                cv2.fillPoly(out, [pts], value, cv2.LINE_8, _SHIFT)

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

    def _light_labels(self, fr: _Frame, instance: np.ndarray, drawn: dict[int, list[int]],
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
            cv2.fillConvexPoly(mask, np.round((uv - [c0, r0]) * _ONE).astype(np.int32), 1, cv2.LINE_8, _SHIFT)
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

    def _glow(self, img: np.ndarray, fr: _Frame, labels: list[LightLabel], gains: np.ndarray,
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
                                  * (_LAMP_LIT[lab.color] * gains)).astype(np.float32)

    def _mover_shadows(self, fr: _Frame, mv: _BoxSet) -> np.ndarray:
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
                cv2.fillPoly(out, [np.round(uv * _ONE).astype(np.int32)], val, cv2.LINE_AA, _SHIFT)
        return out

    # -- the frame ------------------------------------------------------------------------

    def render(self, T_world_vehicle, *, direct_lanelets: Collection[int],
               movers: Sequence[Box3d] = (), appearance: Appearance | None = None,
               light_states: Mapping[int, str] | None = None,
               rng: np.random.Generator | None = None) -> RenderedFrame:
        """Render one frame.

        Args:
            T_world_vehicle: vehicle pose (gtsam.Pose3 or 4×4).
            direct_lanelets: ids of the lanelets labelled *direct* (the ego route); every other
                road lanelet is *alternative*.
            movers: moving boxes (cars) of this frame.
            appearance: the frame's look; default :class:`Appearance`.
            light_states: lit lamp per light id; lights not given take
                :meth:`default_light_states`.
            rng: noise of this frame; default: derived from the renderer's seed and the pose.
        """
        M = self._pose(T_world_vehicle)
        direct = {int(i) for i in direct_lanelets}
        unknown = sorted(direct - set(self.world.map.lanelets))
        if unknown:
            raise ValueError(f"direct_lanelets: {unknown[:5]} are not lanelets of the map")
        app = Appearance() if appearance is None else appearance
        if not isinstance(app, Appearance):
            raise ValueError(f"appearance must be an Appearance, got {type(app).__name__}")
        states = self._states(light_states)
        rng = self._frame_rng(M) if rng is None else rng
        mv = _box_set(list(movers), self.world.terrain, False, self.seed)
        T_wc = M @ self._Tvc
        sun, amb, direct_k, norm = _lighting(app)
        fr = _Frame(T_wc[:3, :3], T_wc[:3, 3], sun, amb, direct_k, norm)
        view_axis = fr.R @ (self._Kinv @ np.array([(self.W - 1) / 2, (self.H - 1) / 2, 1.0]))
        view_axis /= np.linalg.norm(view_axis)
        H, W = self.H, self.W

        D = self._rays @ fr.R.T.astype(np.float32)                 # (N,3) world directions
        t, hit, t_low, D_low, sin_low = self._intersect(fr, D)
        canvas = _Canvas(H, W, self._K)
        light_ids = self._draw_objects(fr, mv, states, canvas)
        colors, planes, inst = canvas.luts()
        ids = canvas.ids.ravel()
        invz = (np.take(planes[:, 0], ids) * self._u + np.take(planes[:, 1], ids) * self._v
                + np.take(planes[:, 2], ids))
        obj = (ids > 0) & (invz * (np.where(hit, t, np.float32(1e7)) * np.float32(1.01) + np.float32(0.05))
                           >= 1.0)
        ground = hit & ~obj
        sky = ~(hit | obj)
        grows = np.flatnonzero(ground.reshape(H, W).any(axis=1))      # rows with visible ground
        band = (int(grows[0]), int(grows[-1]) + 1) if len(grows) else (0, 0)
        rgba, grain, road = self._ground_color(fr, D, t, t_low, D_low, sin_low, band)
        road &= hit
        shadow = rgba[:, 3]
        if len(mv.corners):
            shadow = np.maximum(shadow, self._mover_shadows(fr, mv).ravel())

        # colour, one channel plane at a time: ground · light + objects, hazed toward the
        # horizon colour, plus the sky; then exposure and white balance
        sin_el = max(float(sun[2]), 0.0)
        g_lit = np.float32((amb + direct_k * sin_el) / norm)
        g_shadow = np.float32(direct_k * sin_el / norm / 255.0)
        dist = np.where(obj, self._ray_norm / np.maximum(invz, np.float32(1e-9)),
                        np.where(ground, t * self._ray_norm, np.float32(0.0)))
        h = np.exp(np.float32(-app.haze) * dist)
        a = (g_lit - g_shadow * shadow.astype(np.float32)) * (h * ground) * grain
        hz = np.float32(1.0) - h
        oid = np.where(obj, ids, 0)
        sky_idx = self._sky_index(D, sky)
        sky_lut = self._sky_lut(app)
        glow = self._sun_glow(app, D, sky, view_axis)
        gains = (app.exposure * app.white_balance()).astype(np.float32)
        hor = np.asarray(app.sky_horizon, np.float32)
        tint = np.array([1.0, 0.95, 0.85], np.float32)
        chans = []
        for ch in range(3):
            x = rgba[:, ch].astype(np.float32)
            x *= a
            x += np.take(colors[:, ch], oid) * h
            x += hz * hor[ch]
            x += np.take(sky_lut[:, ch], sky_idx)
            if glow is not None:
                x += glow * tint[ch]
            x *= gains[ch]
            chans.append(x.reshape(H, W))
        img = cv2.merge(chans)

        drivable = self._drivable_fill(fr, direct, None if self.ground.flat else t.reshape(H, W))
        drivable[~(road & ~obj).reshape(H, W)] = BACKGROUND
        instance = np.where(obj, np.take(inst, ids), -1).astype(np.int32).reshape(H, W)
        lights = self._light_labels(fr, instance, light_ids, states)
        self._glow(img, fr, lights, gains, app.haze)
        if app.motion_blur_px >= 0.75:
            img = linear_blur(img, app.motion_blur_px, app.motion_blur_angle)
        if app.noise_sigma > 0:
            dy, dx = (int(v) for v in rng.integers(0, 32, 2))
            img = cv2.scaleAdd(self._noise[dy:dy + H, dx:dx + W], float(app.noise_sigma), img)
        np.clip(img, 0, 255, out=img)
        image = (img + 0.5).astype(np.uint8)
        return RenderedFrame(image=image, drivable=drivable, lights=lights, instance=instance)
