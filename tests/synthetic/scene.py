"""A textured synthetic world in a local ENU frame and a vectorised ray caster.

The world is a set of planar surfaces (an infinite ground plane, two vertical
facades of finite height parallel to the track, a few boxes).  Every surface
carries a texture that is a deterministic function of the world point: the
point's in-plane coordinates (metres, along the surface's two axes) index a
periodic multi-octave value-noise tile.  One world point therefore has the same
colour in every view, which is what stereo matching and relocalisation tests
need.  There is no lighting and no fog: a surface's colour is its albedo.

Frames (see DESIGN.md): ``enu`` is the world frame, ``cam`` is OpenCV
(x right, y down, z forward).  Pixels are (u, v) = (column, row) with the
centre of the top-left pixel at (0, 0).

This module does not import mri3d.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np

SKY_RGB = (178.0, 206.0, 235.0)
TEXEL_M = 0.02          # texture tile sampling step on every surface, metres
TILE_TEXELS = 2048      # periodic tile: 40.96 m before a surface's texture repeats
T_MIN_M = 1e-3          # nearest accepted ray parameter (render: depth in metres; intersect: direction lengths)
GROUND_ALONG_TRACK_TEXTURE_SCALE = 0.25  # ground texture stretched x4 along the track (offsets foreshortening)
OCTAVE_EXPONENT = 0.25    # octave amplitude ~ spacing**this (flatter = more fine detail)


@dataclass(frozen=True)
class Surface:
    """A planar patch: X = origin + s * axis_a + q * axis_b, s in s_range, q in q_range.

    Ranges may be infinite.  The texture coordinates (metres) of a point are
    ``(s * texture_scale[0], q * texture_scale[1]) + TEXEL_M * texture_offset_texels``.
    """

    name: str
    origin: np.ndarray
    axis_a: np.ndarray
    axis_b: np.ndarray
    s_range: tuple[float, float]
    q_range: tuple[float, float]
    tint_rgb: tuple[float, float, float]
    texture_offset_texels: tuple[float, float] = (0.0, 0.0)
    texture_scale: tuple[float, float] = (1.0, 1.0)   # texture metres per metre along a, b

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.axis_a, self.axis_b)


@lru_cache(maxsize=2)
def texture_tile(seed: int) -> np.ndarray:
    """(TILE, TILE, 3) float32 RGB factors in about [0, 1]: periodic value noise.

    Luminance: 8 octaves of value noise (lattice spacing 256 .. 2 texels, i.e.
    5.12 m .. 4 cm), amplitudes ~ spacing**OCTAVE_EXPONENT.  Colour: two coarse
    octaves per channel, +-20 %.  Every octave's lattice divides the tile, so the tile
    wraps seamlessly.
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x4B495454]))
    n = TILE_TEXELS

    def octave(spacing: int) -> np.ndarray:
        """Periodic value noise: smoothstep interpolation of a random lattice, separable."""
        cells = n // spacing
        lattice = rng.random((cells, cells), dtype=np.float32)
        x = np.arange(n) / spacing
        i0 = np.floor(x).astype(np.int64)
        f = x - i0
        f = f * f * (3.0 - 2.0 * f)              # smoothstep fade
        w = np.zeros((n, cells), np.float32)     # interpolation weights, rows sum to 1
        w[np.arange(n), i0 % cells] += 1.0 - f
        w[np.arange(n), (i0 + 1) % cells] += f
        return w @ lattice @ w.T

    lum = np.zeros((n, n), np.float32)
    total = 0.0
    for spacing in (256, 128, 64, 32, 16, 8, 4, 2):
        amp = float(spacing) ** OCTAVE_EXPONENT
        lum += np.float32(amp) * octave(spacing)
        total += amp
    lum /= total
    lo, hi = np.percentile(lum, [1.0, 99.0])
    lum = np.clip((lum - lo) / (hi - lo), 0.0, 1.0)
    tile = np.empty((n, n, 3), np.float32)
    for c in range(3):
        chroma = 0.6 * octave(128) + 0.4 * octave(32)
        tile[..., c] = (0.15 + 0.85 * lum) * (0.8 + 0.4 * chroma)
    return tile / tile.max()


@dataclass
class Scene:
    """Surfaces in ENU; ``render`` for images, ``hit_points`` / ``intersect`` for float64 truth."""

    surfaces: tuple[Surface, ...]
    seed: int = 0
    sky_rgb: tuple[float, float, float] = SKY_RGB
    info: dict = field(default_factory=dict)

    # ------------------------------------------------------------ geometry
    def _cast(self, c: np.ndarray, dot, shape, dtype, window=None):
        """Nearest positive hit for rays c + t d.

        ``dot(v, sl)`` returns d . v over the index window ``sl`` (a tuple of
        slices).  ``window(surface)`` returns the window to test for that
        surface, or None to skip it (culling); default: everything.
        Returns t, surface index (-1 = none), and the hit's texture
        coordinates (metres, including the surface's texture offset).
        """
        t_best = np.full(shape, np.inf, dtype)
        idx = np.full(shape, -1, np.int16)
        s_best = np.zeros(shape, dtype)
        q_best = np.zeros(shape, dtype)
        full = tuple(slice(None) for _ in shape)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for j, srf in enumerate(self.surfaces):
                sl = full if window is None else window(srf)
                if sl is None:
                    continue
                rel = np.asarray(c, np.float64) - srf.origin
                tb = t_best[sl]
                t = dtype(float(-(rel @ srf.normal))) / dot(srf.normal, sl)
                win = t > T_MIN_M
                win &= t < tb
                off_s, off_q = (TEXEL_M * o for o in srf.texture_offset_texels)
                s = dot(srf.axis_a, sl)
                s *= t
                s += dtype(float(rel @ srf.axis_a))
                q = dot(srf.axis_b, sl)
                q *= t
                q += dtype(float(rel @ srf.axis_b))
                for val, (lo, hi) in ((s, srf.s_range), (q, srf.q_range)):
                    if np.isfinite(lo):
                        win &= val >= lo
                    if np.isfinite(hi):
                        win &= val <= hi
                if srf.texture_scale[0] != 1.0:
                    s *= dtype(srf.texture_scale[0])
                if srf.texture_scale[1] != 1.0:
                    q *= dtype(srf.texture_scale[1])
                s += dtype(off_s)
                q += dtype(off_q)
                np.copyto(tb, t, where=win)
                np.copyto(s_best[sl], s, where=win)
                np.copyto(q_best[sl], q, where=win)
                np.copyto(idx[sl], np.int16(j), where=win)
        return t_best, idx, s_best, q_best

    def intersect(self, origin_enu, dirs_enu):
        """Float64 ray cast: origin (3,), directions (N, 3) in ENU (any length).

        Returns (points (N,3) ENU, surface index (N,) with -1 for sky,
        ray parameter t (N,) in units of the given direction lengths).
        """
        d = np.atleast_2d(np.asarray(dirs_enu, np.float64))
        c = np.asarray(origin_enu, np.float64)
        t, idx, _, _ = self._cast(c, lambda v, sl: d[sl] @ v, (d.shape[0],), np.float64)
        pts = c + t[:, None] * d
        pts[idx < 0] = np.nan
        return pts, idx.astype(np.int64), t

    def pixel_rays(self, K, T_enu_from_cam, uv):
        """ENU origin (3,) and unit ray directions (N,3) of pixels uv (N,2) (u=col, v=row)."""
        uv = np.atleast_2d(np.asarray(uv, np.float64))
        x = np.linalg.solve(np.asarray(K, np.float64), np.vstack([uv.T, np.ones(len(uv))]))
        d = (np.asarray(T_enu_from_cam, np.float64)[:3, :3] @ x).T
        return np.asarray(T_enu_from_cam, np.float64)[:3, 3].copy(), d / np.linalg.norm(d, axis=1, keepdims=True)

    def hit_points(self, K, T_enu_from_cam, uv):
        """ENU points seen at pixels uv (N,2), and the surface index (-1 = sky)."""
        c, d = self.pixel_rays(K, T_enu_from_cam, uv)
        pts, idx, _ = self.intersect(c, d)
        return pts, idx

    # ------------------------------------------------------------ rendering
    def render(self, K, T_enu_from_cam, size_px, *, gray=False, supersample=2, return_maps=False):
        """Render an image (RGB uint8 (H,W,3), or gray (H,W) when gray=True).

        size_px = (width, height).  supersample x supersample samples per
        pixel on a regular grid centred on the pixel centre, box-averaged.
        With return_maps, also returns the per-sample surface index at
        supersampled resolution (H*ss, W*ss).
        """
        W, H = int(size_px[0]), int(size_px[1])
        ss = int(supersample)
        K = np.asarray(K, np.float64)
        T = np.asarray(T_enu_from_cam, np.float64)
        f32 = np.float32
        u = (np.arange(W * ss) + 0.5) / ss - 0.5
        v = (np.arange(H * ss) + 0.5) / ss - 0.5
        Kinv = np.linalg.inv(K)
        # ray in cam = Kinv @ [u, v, 1]; ray in ENU = R @ that; d . n is affine in (u, v)
        M = T[:3, :3] @ Kinv                     # d_enu = M @ [u, v, 1]

        c = T[:3, 3]

        def dot(n, sl):
            m = M.T @ n                          # d . n = m0 u + m1 v + m2
            rs, cs = sl
            return (m[0] * u[cs]).astype(f32)[None, :] + (m[1] * v[rs] + m[2]).astype(f32)[:, None]

        def window(srf):
            """Sample window covering a finite rectangle's image, None if not visible."""
            if not all(np.isfinite(r).all() for r in (srf.s_range, srf.q_range)):
                return (slice(None), slice(None))
            corners = np.array([srf.origin + a * srf.axis_a + b * srf.axis_b
                                for a in srf.s_range for b in srf.q_range])
            xc = (corners - c) @ T[:3, :3]       # camera coordinates (rows of R' (X - c))
            z = xc[:, 2]
            if np.all(z <= 0):
                return None
            if np.any(z <= 1e-3):
                return (slice(None), slice(None))
            uvw = xc @ K.T
            pu, pv = uvw[:, 0] / z, uvw[:, 1] / z
            c0 = int(np.floor((pu.min() - 1.0 + 0.5) * ss - 0.5))
            c1 = int(np.ceil((pu.max() + 1.0 + 0.5) * ss - 0.5)) + 1
            r0 = int(np.floor((pv.min() - 1.0 + 0.5) * ss - 0.5))
            r1 = int(np.ceil((pv.max() + 1.0 + 0.5) * ss - 0.5)) + 1
            c0, c1 = max(c0, 0), min(c1, W * ss)
            r0, r1 = max(r0, 0), min(r1, H * ss)
            if c0 >= c1 or r0 >= r1:
                return None
            return (slice(r0, r1), slice(c0, c1))

        _, idx, s, q = self._cast(c, dot, (H * ss, W * ss), f32, window)

        # texture coordinates in texels, wrapped into the tile (remap's fixed point needs small values)
        P = f32(TILE_TEXELS)
        mx = s * f32(1.0 / TEXEL_M)
        my = q * f32(1.0 / TEXEL_M)
        for m_ in (mx, my):
            m_ -= np.floor(m_ * f32(1.0 / TILE_TEXELS)) * P
        sel = idx.astype(np.intp)
        sel[idx < 0] = len(self.surfaces)
        tex = cv2.remap(texture_tile(self.seed), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        tints = np.array([srf.tint_rgb for srf in self.surfaces] + [(0.0, 0.0, 0.0)], np.float32)
        img = tex * np.take(tints, sel, axis=0)
        img[idx < 0] = np.asarray(self.sky_rgb, np.float32)
        if gray:
            img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        if ss > 1:
            img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
        out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        return (out, idx) if return_maps else out


# ---------------------------------------------------------------- builder
def _box_faces(name, centre_en, ground_up, half_along, half_across, height, yaw, u_dir, w_dir, tint, rng):
    """Four vertical sides and the top of a box standing on the ground."""
    c, s_ = np.cos(yaw), np.sin(yaw)
    ax = c * u_dir + s_ * w_dir                  # box's own horizontal axes
    ay = -s_ * u_dir + c * w_dir
    up = np.array([0.0, 0.0, 1.0])
    base = np.array([centre_en[0], centre_en[1], ground_up])
    faces = []
    for n, (sign, axis, half_n, other, half_o) in enumerate(((1, ax, half_along, ay, half_across),
                                                             (-1, ax, half_along, ay, half_across),
                                                             (1, ay, half_across, ax, half_along),
                                                             (-1, ay, half_across, ax, half_along))):
        faces.append(Surface(f"{name}_side{n}", base + sign * half_n * axis, other, up,
                             (-half_o, half_o), (0.0, height), tint,
                             tuple(rng.uniform(0, TILE_TEXELS, 2))))
    faces.append(Surface(f"{name}_top", base + height * up, ax, ay,
                         (-half_along, half_along), (-half_across, half_across), tint,
                         tuple(rng.uniform(0, TILE_TEXELS, 2))))
    return faces


def build_scene(track_enu, ground_up, *, facade_offset_m=7.0, facade_height_m=12.0,
                boxes=True, seed=0) -> Scene:
    """World around a track.

    track_enu: (N,3) ENU positions along the drive (N >= 2); the facades are
    parallel to the least-squares straight line through their (east, north).
    ground_up: the ground plane's up coordinate.
    """
    P = np.asarray(track_enu, np.float64)[:, :2]
    mean = P.mean(axis=0)
    _, _, vt = np.linalg.svd(P - mean)
    u2 = vt[0]
    if (P[-1] - P[0]) @ u2 < 0:                  # +u along the direction of travel
        u2 = -u2
    u_dir = np.array([u2[0], u2[1], 0.0])
    w_dir = np.array([-u2[1], u2[0], 0.0])       # left of travel
    up = np.array([0.0, 0.0, 1.0])
    inf = np.inf
    o = np.array([mean[0], mean[1], ground_up])
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x424F58]))
    surfaces = [
        Surface("ground", o, u_dir, w_dir, (-inf, inf), (-inf, inf), (235.0, 228.0, 210.0),
                tuple(rng.uniform(0, TILE_TEXELS, 2)), (GROUND_ALONG_TRACK_TEXTURE_SCALE, 1.0)),
        Surface("facade_left", o + facade_offset_m * w_dir, u_dir, up, (-inf, inf),
                (0.0, facade_height_m), (255.0, 215.0, 170.0), tuple(rng.uniform(0, TILE_TEXELS, 2))),
        Surface("facade_right", o - facade_offset_m * w_dir, u_dir, up, (-inf, inf),
                (0.0, facade_height_m), (200.0, 225.0, 255.0), tuple(rng.uniform(0, TILE_TEXELS, 2))),
    ]
    s_start = (P[0] - mean) @ u2
    if boxes:
        for k, (ds, lat, ha, hc, h, yaw, tint) in enumerate((
                (14.0, 4.2, 1.0, 0.8, 1.4, 0.35, (255.0, 170.0, 150.0)),
                (26.0, -4.5, 1.5, 1.0, 2.2, -0.25, (170.0, 255.0, 170.0)))):
            centre = mean + (s_start + ds) * u2 + lat * w_dir[:2]
            surfaces += _box_faces(f"box{k}", centre, ground_up, ha, hc, h, yaw, u_dir, w_dir, tint, rng)
    return Scene(tuple(surfaces), seed=seed,
                 info={"track_dir_enu": u_dir, "left_dir_enu": w_dir, "track_mean_en": mean,
                       "ground_up": float(ground_up)})


def look(position, yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """T_enu_from_cam of an OpenCV camera at ``position`` (ENU m) heading ``yaw_deg`` (from east,
    counter-clockwise) and pitched ``pitch_deg`` up."""
    y, p = np.radians(yaw_deg), np.radians(pitch_deg)
    fwd = np.array([np.cos(y) * np.cos(p), np.sin(y) * np.cos(p), np.sin(p)])
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([right, down, fwd])
    T[:3, 3] = position
    return T
