"""Ground: each pixel's ray meets the terrain; its colour from the ground rasters, the sky and the sun's glow."""

from __future__ import annotations

import cv2
import numpy as np

from .appearance import Appearance
from .common import DETAIL_M, DETAIL_PX, GRAIN, MARCH_FROM, MAX_GROUND, Frame


class GroundRays:
    """Mixin of :class:`~sparseloc.sim.render.renderer.Renderer`: the ground and the sky."""

    # -- ground ---------------------------------------------------------------------------

    def _terrain_at(self, X: np.ndarray, Y: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """(n,3) terrain raster (height, dz/dx, dz/dy) at world points X, Y (n,)."""
        g = self.ground.terrain_grid
        mx = ((X - np.float32(g.x0)) * np.float32(1.0 / g.resolution)).reshape(shape)
        my = ((Y - np.float32(g.y0)) * np.float32(1.0 / g.resolution)).reshape(shape)
        out = cv2.remap(self.ground.terrain, mx.astype(np.float32), my.astype(np.float32),
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(-1, 3)

    def _intersect(self, fr: Frame, D: np.ndarray) -> tuple[np.ndarray, ...]:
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
        march = np.flatnonzero((~ok_l | (t > MARCH_FROM)) & can)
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

    def _newton(self, fr: Frame, Dm: np.ndarray, t: np.ndarray, ok: np.ndarray,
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

    def _ground_color(self, fr: Frame, D: np.ndarray, t: np.ndarray, t_low: np.ndarray,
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
            kd, p, ip = np.float32(res / DETAIL_M), np.float32(DETAIL_PX), np.float32(1.0 / DETAIL_PX)
            dx, dy = X[a:b] * kd, Y[a:b] * kd
            dx = (dx - np.floor(dx * ip) * p).reshape(-1, W)      # np.mod is 10x slower
            dy = (dy - np.floor(dy * ip) * p).reshape(-1, W)
            det = cv2.remap(self._detail, dx, dy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP).ravel()
            wd = np.clip(-L[a:b], 0.0, 1.0) * np.float32(GRAIN / 40.0)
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
