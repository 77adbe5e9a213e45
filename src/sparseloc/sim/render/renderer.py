"""The renderer: a world and a camera in; per vehicle pose, an RGB frame and its labels out."""

from __future__ import annotations

import hashlib
from collections.abc import Collection, Mapping, Sequence

import cv2
import numpy as np

from ...geometry import PinholeCamera, as_matrix
from ...observation import BACKGROUND
from ..ground import GroundRasters, build_ground_rasters, periodic_noise
from ..shapes import lanelet_bounds, lanelet_polygon
from ..signals import SignalPlan
from ..world import Box3d, World
from .appearance import Appearance, frame_lighting
from .common import (
    DETAIL_PX,
    LIGHT_COLORS,
    LOW,
    MARCH_STEPS,
    MAX_GROUND,
    Frame,
    RenderedFrame,
)
from .effects import (
    PUDDLE_SIZE,
    PUDDLE_TEXEL,
    bloom,
    headlight_illuminance,
    puddle_texture,
    rain,
    sun_glare,
    wet_road,
)
from .geometry import Canvas, linear_blur, zipper
from .ground_rays import GroundRays
from .labels import LabelPainter
from .objects import ObjectPainter
from .scene import box_set, light_set, tree_set


class Renderer(GroundRays, ObjectPainter, LabelPainter):
    """Renders frames of one world through one camera.

    Args:
        world: the world (map, terrain, ground, markings, curbs, boxes, trees).
        camera: the camera; its image size is the frame size.
        ground_resolution: metres per pixel of the finest top-down raster.
        seed: seed of textures, facades, tree crowns, default light states and of each frame's
            noise when ``render`` gets no ``rng``.
        max_distance: objects farther than this (m) are not drawn.
        sun: (3,) unit vector toward the sun the ground shadows are baked for (default: the
            world's default sun, elevation 55°); a low sun casts long shadows.
    """

    def __init__(self, world: World, camera: PinholeCamera, *, ground_resolution: float = 0.1,
                 seed: int = 0, max_distance: float = 300.0, sun: np.ndarray | None = None):
        if not isinstance(world, World):
            raise ValueError(f"world must be a sparseloc.sim.World, got {type(world).__name__}")
        if not isinstance(camera, PinholeCamera):
            raise ValueError(f"camera must be a PinholeCamera, got {type(camera).__name__}")
        W, H = camera.width, camera.height
        K = camera.K
        if not (-0.5 <= K[0, 2] <= W - 0.5 and -0.5 <= K[1, 2] <= H - 0.5):
            raise ValueError(f"camera: principal point ({K[0, 2]:.1f}, {K[1, 2]:.1f}) lies outside "
                             f"its {W}x{H} image: intrinsics and image size do not match")
        if W >= 32767 or H >= 32767 or W < LOW or H < LOW:
            raise ValueError(f"camera: image size {W}x{H} cannot be rendered")
        Tvc = camera.T_vehicle_camera.matrix()
        if not np.all(np.isfinite(Tvc)):
            raise ValueError("camera: T_vehicle_camera is not finite")
        if not (np.isfinite(max_distance) and max_distance > 0):
            raise ValueError(f"max_distance must be positive, got {max_distance}")
        self.world, self.camera, self.seed = world, camera, int(seed)
        self.max_distance = float(max_distance)
        self.ground: GroundRasters = build_ground_rasters(world, ground_resolution, self.seed, sun=sun)
        self._puddles: np.ndarray | None = None    # made on the first wet frame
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
        # coarse ray grid: sample centres of LOW×LOW blocks (what cv2.resize assumes)
        hl, wl = -(-H // LOW), -(-W // LOW)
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
        # near-field grain: a periodic texture of DETAIL_M texels, for ground magnified beyond
        # the rasters' resolution
        self._detail = np.clip(128 + 40 * periodic_noise(rng, DETAIL_PX, 0.7), 0, 255).astype(np.uint8)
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
        self._march_t = np.geomspace(1.0, MAX_GROUND, MARCH_STEPS).astype(np.float32)
        self._boxes = box_set(world.boxes, world.terrain, not self.ground.flat, self.seed)
        self._trees = tree_set(world.trees, self.seed)
        self._lights = light_set(world.map)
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
        mv = box_set(list(movers), self.world.terrain, False, self.seed)
        T_wc = M @ self._Tvc
        sun, amb, direct_k, norm = frame_lighting(app)
        fr = Frame(T_wc[:3, :3], T_wc[:3, 3], sun, amb, direct_k, norm)
        view_axis = fr.R @ (self._Kinv @ np.array([(self.W - 1) / 2, (self.H - 1) / 2, 1.0]))
        view_axis /= np.linalg.norm(view_axis)
        H, W = self.H, self.W

        D = self._rays @ fr.R.T.astype(np.float32)                 # (N,3) world directions
        t, hit, t_low, D_low, sin_low = self._intersect(fr, D)
        canvas = Canvas(H, W, self._K)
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
        oh = h           # light on each object pixel (hazed)
        if app.conditioned:
            a, oh = self._scene_light(app, M, fr, D, t, invz, obj, ground, oid, canvas, a, h, grain)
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
            x += np.take(colors[:, ch], oid) * oh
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
        if app.conditioned:
            img = self._weather(img, app, fr, D, t, sky, ground, road & ~obj, gains, rng)
        if app.motion_blur_px >= 0.75:
            img = linear_blur(img, app.motion_blur_px, app.motion_blur_angle)
        if app.noise_sigma > 0:
            dy, dx = (int(v) for v in rng.integers(0, 32, 2))
            img = cv2.scaleAdd(self._noise[dy:dy + H, dx:dx + W], float(app.noise_sigma), img)
        np.clip(img, 0, 255, out=img)
        image = (img + 0.5).astype(np.uint8)
        return RenderedFrame(image=image, drivable=drivable, lights=lights, instance=instance)

    # -- harder worlds (sparseloc.sim.conditions): only when Appearance.conditioned ----------

    def _scene_light(self, app: Appearance, M: np.ndarray, fr: Frame, D, t, invz, obj, ground, oid,
                     canvas: Canvas, a: np.ndarray, h: np.ndarray, grain: np.ndarray):
        """Light of a dark scene: daylight scaled by ``app.light_level`` on everything but what
        glows itself (lit lamps and windows, brighter against the dark), plus the low beams.
        Returns the ground factor (N,) and the object-pixel factor (N,) of the frame's pixels."""
        ll = np.float32(app.light_level)
        emissive = np.take(canvas.emissive[:canvas.n], oid) & obj
        E = np.float32(0.0)
        if app.headlights > 0:
            depth = np.where(obj, np.float32(1.0) / np.maximum(invz, np.float32(1e-9)),
                             np.where(ground, t, np.float32(0.0)))
            Pw = fr.c.astype(np.float32) + depth[:, None] * D
            Pv = (Pw - M[:3, 3].astype(np.float32)) @ M[:3, :3].astype(np.float32)
            E = headlight_illuminance(Pv, app.headlights) * (ground | obj)
        a = a * ll + E * (h * ground) * grain
        glow = np.float32(1.0 + 1.5 * (1.0 - app.light_level))
        oh = h * np.where(emissive, glow, ll + E)
        return a, oh

    def _weather(self, img: np.ndarray, app: Appearance, fr: Frame, D, t, sky, ground, road,
                 gains: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Wet road, glare toward the sun, bloom of bright lamps and falling rain (as asked)."""
        H, W = self.H, self.W
        if app.wet > 0:
            if self._puddles is None:
                self._puddles = puddle_texture(self.seed)
            k, p = np.float32(1.0 / PUDDLE_TEXEL), np.float32(PUDDLE_SIZE)
            tg = np.where(ground, t, np.float32(0.0))
            gx = (np.float32(fr.c[0]) + tg * D[:, 0]) * k
            gy = (np.float32(fr.c[1]) + tg * D[:, 1]) * k
            gx = (gx - np.floor(gx / p) * p).reshape(H, W)
            gy = (gy - np.floor(gy / p) * p).reshape(H, W)
            puddles = cv2.remap(self._puddles, gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
            elevation = (D[:, 2] / self._ray_norm).reshape(H, W)
            img = wet_road(img, elevation, road.reshape(H, W), ground.reshape(H, W), puddles, app.wet)
        if app.glare > 0 and app.sun_elevation > -0.05:
            sun = app.sun.astype(np.float32)
            cos_to_sun = ((D @ sun) / self._ray_norm).reshape(H, W)
            d = sun @ fr.R.astype(np.float32)           # the sun's direction in the camera frame
            sun_px, visible = None, 0.3
            if d[2] > 1e-3:
                sun_px = (self._K @ (d / d[2]))[:2]
                u, v = int(round(sun_px[0])), int(round(sun_px[1]))
                inside = 0 <= u < W and 0 <= v < H
                visible = (1.0 if sky.reshape(H, W)[v, u] else 0.15) if inside else 0.8
            img = sun_glare(img, cos_to_sun, app.glare, visible, sun_px, gains)
        if app.bloom > 0:
            img = bloom(img, app.bloom)
        if app.rain > 0:
            img = rain(img, app.rain, rng)
        return img
