"""Monoplotting: a point from ONE image, where its ray meets a terrain model (DSM), with a covariance.

The ray of a raw pixel (lens distortion removed with the camera's model) leaves the projection centre c
along d = R_enu_from_cam K^-1 (u, v, 1). The DSM is a GeoTIFF of heights: a terrain map's elevation grid
(``mri3d terrain build --grid``, ENU up of the project frame on its local transverse Mercator) or any
DSM whose heights are ellipsoidal (WGS 84), in any projected or geographic CRS. Along the ray, g(s) =
up(c + s d) - Z(c + s d), the point's height above the surface (Z sampled bilinearly at the point's
horizontal position), is evaluated every half cell from 0.5 m out to ``max_range_m``; from where the ray
enters the DSM's data, the first change of sign from above to below is refined by bisection to 1e-6 m.
Refused (``GeometryError``): a ray that enters the data below the surface (a camera below it, or a gap),
that leaves the data or reaches ``max_range_m`` before it meets the surface, or within 1 degree of
grazing it.

Covariance, first order: the point is the intersection of the ray with the surface's tangent plane at the
hit (gradient from the DSM, central differences over one cell). It is differentiated (central differences)
with respect to the 6 pose parameters (projection centre e, n, u in metres; a small rotation theta_e,
theta_n, theta_u in radians applied in ENU, R' = exp([theta]x) R, the order and convention of the stored
6x6 pose covariance), the pixel (u, v) and the DSM's height error, then C = J diag(C_pose, sigma_px^2 I,
sigma_dsm^2) J'. ``sigma_dsm_m`` is the DSM's own 1-sigma height error, which a GeoTIFF does not carry:
the caller states it (default 0.10 m). The parts are reported separately (pose, pixel, DSM).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mri3d.catalog import check_id, project_frame
from mri3d.db.store import Store
from mri3d.errors import GeometryError, InputError, NotFoundError
from mri3d.frames.geodesy import LocalFrame
from mri3d.measure.cache import ByteLRU
from mri3d.measure.rays import DEFAULT_SIGMA_PX, StoredCamera, check_pixel, load_camera
from mri3d.vision.rectification import undistorted_pixels

DEFAULT_SIGMA_DSM_M = 0.10
"""Default 1-sigma height error of a DSM, metres, when the caller does not state one."""

DEFAULT_MAX_RANGE_M = 200.0
DSM_CACHE = ByteLRU(256 * 1024 * 1024, lambda dsm: dsm.band.nbytes)
"""Terrain grids read once per process, keyed by file (path, modification time, size), heights and frame."""
MIN_INCIDENCE_DEG = 1.0
"""A ray closer than this to grazing the surface is refused: the hit moves without bound along it."""

FIELD = "px"


class Dsm:
    """Heights of a GeoTIFF as a function of ENU horizontal position in one project frame (NaN: no data).

    ``heights``: "enu" (the band holds ENU up of ``frame``, as mri3d's terrain grids do) or "ellipsoidal"
    (WGS 84 ellipsoidal heights; converted to ENU up at each sample).
    """

    def __init__(self, path: str | Path, frame: LocalFrame, heights: str = "ellipsoidal", label: str | None = None):
        import rasterio
        from pyproj import CRS

        if heights not in ("enu", "ellipsoidal"):
            raise InputError("must be 'enu' or 'ellipsoidal'", "dsm_heights")
        try:
            with rasterio.open(path) as src:
                band = src.read(1).astype(np.float64)
                nodata, crs_wkt, transform = src.nodata, src.crs.to_wkt() if src.crs else None, src.transform
        except rasterio.errors.RasterioIOError as exc:
            raise InputError(f"cannot be read as a GeoTIFF: {exc}", "dsm") from None
        if crs_wkt is None:
            raise InputError("has no CRS: its positions cannot be placed", "dsm")
        if transform.b != 0 or transform.d != 0:
            raise InputError("is rotated or sheared; only north-up rasters are read", "dsm")
        if nodata is not None and not np.isnan(nodata):
            band[band == nodata] = np.nan
        self.band, self.frame, self.heights, self.label = band, frame, heights, label or str(path)
        self.x0, self.dx, self.y0, self.dy = transform.c, transform.a, transform.f, transform.e
        crs = CRS.from_wkt(crs_wkt)
        self.cell_m = self._cell_size_m(crs)
        self._crs, self._transformer = crs, None
        # mri3d's own terrain grids are ENU rasters labelled with the frame's local transverse Mercator
        # (mri3d.terrain.grid.write_geotiff): their x, y are the frame's e, n, read without PROJ
        from mri3d.terrain.grid import local_tmerc

        self.enu_grid = heights == "enu" and crs.equals(CRS.from_proj4(local_tmerc(frame).replace(" +type=crs", "")),
                                                        ignore_axis_order=True)

    def _cell_size_m(self, crs) -> float:
        if crs.is_geographic:
            return abs(self.dy) * 111_320.0
        return min(abs(self.dx), abs(self.dy)) * crs.axis_info[0].unit_conversion_factor

    def up(self, points_enu: np.ndarray) -> np.ndarray:
        """(N,) ENU up of the surface below (or above) each (N, 3) ENU point; NaN outside the data."""
        p = np.atleast_2d(points_enu)
        if self.enu_grid:
            return self._bilinear(p[:, 0], p[:, 1])
        geo = self.frame.geodetic_from_enu(p)
        if self._transformer is None:                 # made once, when a sample first needs PROJ (~20 ms)
            from pyproj import Transformer

            self._transformer = Transformer.from_crs("EPSG:4979", self._crs, always_xy=True)
        x, y = self._transformer.transform(geo[:, 1], geo[:, 0])
        z = self._bilinear(np.asarray(x), np.asarray(y))
        if self.heights == "enu":
            return z
        ok = np.isfinite(z)
        out = np.full(len(p), np.nan)
        if ok.any():
            out[ok] = self.frame.enu_from_geodetic(geo[ok, 0], geo[ok, 1], z[ok])[:, 2]
        return out

    def _bilinear(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        col = (x - self.x0) / self.dx - 0.5           # pixel-centre coordinates
        row = (y - self.y0) / self.dy - 0.5
        c0, r0 = np.floor(col).astype(np.int64), np.floor(row).astype(np.int64)
        fc, fr = col - c0, row - r0
        h, w = self.band.shape
        out = np.full(x.shape, np.nan)
        ok = (c0 >= 0) & (r0 >= 0) & (c0 + 1 < w) & (r0 + 1 < h)
        if ok.any():
            c, r, a, b = c0[ok], r0[ok], fc[ok], fr[ok]
            B = self.band
            out[ok] = ((1 - a) * (1 - b) * B[r, c] + a * (1 - b) * B[r, c + 1] + (1 - a) * b * B[r + 1, c]
                       + a * b * B[r + 1, c + 1])
        return out


@dataclass(frozen=True)
class Monoplot:
    X_enu: np.ndarray
    range_m: float
    incidence_deg: float            # angle between the ray and the surface normal (0: looking straight down on it)
    slope_deg: float                # the surface's slope at the hit
    cov_enu: np.ndarray             # (3, 3) total
    cov_pose: np.ndarray
    cov_pixel: np.ndarray
    cov_dsm: np.ndarray


def ray_direction(K: np.ndarray, dist: np.ndarray, R_enu_from_cam: np.ndarray, px: np.ndarray,
                  rectified: bool = False) -> np.ndarray:
    """Unit ENU direction of the ray of raw pixel ``px`` (distortion removed unless the image is rectified)."""
    ideal = px if rectified else undistorted_pixels(np.asarray(px, float).reshape(1, 2), K, dist)[0]
    d = R_enu_from_cam @ np.linalg.solve(K, np.array([ideal[0], ideal[1], 1.0]))
    return d / np.linalg.norm(d)


def intersect_dsm(c_enu: np.ndarray, d_enu: np.ndarray, dsm: Dsm, max_range_m: float = DEFAULT_MAX_RANGE_M) -> float:
    """The range s (m) at which the ray c_enu + s d_enu (camera centre, m; unit direction; ENU) first goes below
    the DSM's surface (see the module docstring)."""
    step = max(0.5 * dsm.cell_m, 0.01)
    s = np.arange(0.5, max_range_m + step, step)
    if len(s) > 200_000:
        raise InputError(f"the ray would need {len(s)} samples of the DSM: a smaller max_range_m", "max_range_m")

    def g(ss) -> np.ndarray:
        """Height above the surface of the ray's points at ranges ``ss`` (m)."""
        ss = np.atleast_1d(ss)
        return c_enu[2] + ss * d_enu[2] - dsm.up(c_enu + np.outer(ss, d_enu))

    first = None
    for start in range(0, len(s), 512):               # march in chunks: most rays meet the ground early
        chunk = s[start:start + 512]
        values = g(chunk)
        valid = np.nonzero(np.isfinite(values))[0]
        if first is None:
            if not len(valid):
                continue
            first = int(valid[0])                     # where the ray enters the DSM's area (may start outside)
            if values[first] <= 0:
                raise GeometryError(f"the ray enters the DSM's area {chunk[first]:.1f} m from the camera already "
                                    f"{-values[first]:.2f} m below its surface (the camera below it, or a gap in "
                                    "the DSM)", FIELD)
            values, chunk = values[first:], chunk[first:]
        below = np.nonzero(~(values > 0))[0]
        if not len(below):
            continue
        k = int(below[0])
        if np.isnan(values[k]):
            raise GeometryError(f"the ray leaves the DSM's data {chunk[k]:.1f} m from the camera before it meets "
                                "the surface", FIELD)
        lo, hi = (chunk[k - 1] if k > 0 else chunk[k] - step), chunk[k]
        while hi - lo > 1e-6:                         # 64 samples a round: 1/64 of the bracket each time
            ss = np.linspace(lo, hi, 65)
            gs = g(ss)
            j = int(np.nonzero(~(gs > 0))[0][0])
            if not np.isfinite(gs[j]):
                raise GeometryError("the DSM has no data where the ray meets it", FIELD)
            lo, hi = ss[max(j - 1, 0)], ss[j]
        return 0.5 * (lo + hi)
    if first is None:
        raise GeometryError(f"the ray does not pass over the DSM's data within {max_range_m:g} m", FIELD)
    raise GeometryError(f"the ray does not meet the DSM within {max_range_m:g} m", FIELD)


def _rotated(R_enu_from_cam: np.ndarray, theta_enu: np.ndarray) -> np.ndarray:
    """``R_enu_from_cam`` turned by the small ENU rotation vector ``theta_enu`` (rad), as the pose covariance's."""
    return cv2.Rodrigues(np.asarray(theta_enu, float).reshape(3, 1))[0] @ R_enu_from_cam


def monoplot_ray(camera: StoredCamera, px, dsm: Dsm, sigma_px: float = DEFAULT_SIGMA_PX,
                 sigma_dsm_m: float = DEFAULT_SIGMA_DSM_M, max_range_m: float = DEFAULT_MAX_RANGE_M) -> Monoplot:
    """The point where the ray of ``px`` (raw pixel) meets ``dsm``, with its covariance (module docstring)."""
    R_enu_from_cam, c_enu = camera.T_enu_from_cam[:3, :3], camera.T_enu_from_cam[:3, 3]
    px = np.asarray(px, float)
    d = ray_direction(camera.K, camera.dist, R_enu_from_cam, px, camera.rectified)
    s = intersect_dsm(c_enu, d, dsm, max_range_m)
    X = c_enu + s * d
    h = 0.5 * dsm.cell_m
    grad = (dsm.up(np.array([X + [h, 0, 0], X - [h, 0, 0], X + [0, h, 0], X - [0, h, 0]])) * [1, -1, 1, -1]) / (2 * h)
    ze, zn = float(grad[0] + grad[1]), float(grad[2] + grad[3])
    if not (math.isfinite(ze) and math.isfinite(zn)):
        ze = zn = 0.0                                   # at the edge of the data: the surface taken as level there
    normal = np.array([-ze, -zn, 1.0])
    normal /= np.linalg.norm(normal)
    incidence = math.degrees(math.acos(min(1.0, abs(float(normal @ d)))))
    if incidence > 90.0 - MIN_INCIDENCE_DEG:
        raise GeometryError(f"the ray grazes the surface ({90 - incidence:.2f} deg from it): the point is not "
                            "determined along the ray", FIELD)

    def hit(params: np.ndarray) -> np.ndarray:
        """The ray of the perturbed camera and pixel against the tangent plane moved up by params[8]."""
        c_p = c_enu + params[:3]
        d_p = ray_direction(camera.K, camera.dist, _rotated(R_enu_from_cam, params[3:6]), px + params[6:8],
                            camera.rectified)
        X0 = X + [0.0, 0.0, params[8]]
        return c_p + (normal @ (X0 - c_p)) / (normal @ d_p) * d_p

    steps = np.array([1e-4] * 3 + [1e-7] * 3 + [1e-3] * 2 + [1e-4])
    J = np.column_stack([(hit(np.eye(9)[k] * steps[k]) - hit(-np.eye(9)[k] * steps[k])) / (2 * steps[k])
                         for k in range(9)])
    cov_pose = J[:, :6] @ camera.covariance @ J[:, :6].T
    cov_pixel = sigma_px ** 2 * J[:, 6:8] @ J[:, 6:8].T
    cov_dsm = sigma_dsm_m ** 2 * np.outer(J[:, 8], J[:, 8])
    return Monoplot(X_enu=X, range_m=float(s), incidence_deg=incidence,
                    slope_deg=math.degrees(math.atan(math.hypot(ze, zn))), cov_enu=cov_pose + cov_pixel + cov_dsm,
                    cov_pose=cov_pose, cov_pixel=cov_pixel, cov_dsm=cov_dsm)


def terrain_dsm(store: Store, frame: LocalFrame, map_id: int | None, drive_name: str) -> Dsm:
    """The elevation grid of terrain map ``map_id`` (None: the newest map of the drive that has one)."""
    from mri3d.terrain.maps import map_file, maps_json

    maps = [m for m in maps_json(store, map_id) if "grid" in m["files"]] if map_id is not None else \
        [m for m in maps_json(store) if "grid" in m["files"] and m["drive"] == drive_name]
    if not maps:
        raise NotFoundError("no terrain map with an elevation grid" + (f" (map {map_id})" if map_id else
                            " for this image's drive: build one with mri3d terrain build --grid ..."), "terrain_map_id")
    m = max(maps, key=lambda x: x["id"])
    heights = "enu" if m["crs"] == "enu (project frame)" else "ellipsoidal"
    path = map_file(store, m["id"], "grid")
    stat = path.stat()
    key = (str(path), stat.st_mtime_ns, stat.st_size, heights, frame.lat_deg, frame.lon_deg, frame.h_m)
    return DSM_CACHE.get_or_compute(key, lambda: Dsm(path, frame, heights,
                                                     label=f"terrain map {m['id']} ({m['drive']})"))


def _check_positive(value, field: str, upper: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (0 < value <= upper):
        raise InputError(f"must be a number in (0, {upper:g}]", field)
    return float(value)


def monoplot(store: Store, image_id: int, px, terrain_map_id: int | None = None, dsm: Dsm | None = None,
             sigma_px=None, sigma_dsm_m=None, max_range_m=None) -> dict:
    """A point from one stored image and a DSM (``dsm``, else a terrain map's grid), as a JSON-able answer."""
    camera = load_camera(store, check_id(image_id, "image_id"))
    uv = check_pixel(camera, px, "px")
    sigma_px = DEFAULT_SIGMA_PX if sigma_px is None else _check_positive(sigma_px, "sigma_px", 100.0)
    sigma_dsm = DEFAULT_SIGMA_DSM_M if sigma_dsm_m is None else _check_positive(sigma_dsm_m, "sigma_dsm_m", 1000.0)
    max_range = DEFAULT_MAX_RANGE_M if max_range_m is None else _check_positive(max_range_m, "max_range_m", 10_000.0)
    frame = project_frame(store, camera.project_id)
    if dsm is None:
        dsm = terrain_dsm(store, frame, terrain_map_id, store.get_image(camera.image_id)["drive_name"])
    m = monoplot_ray(camera, uv, dsm, sigma_px, sigma_dsm, max_range)
    lat, lon, h = frame.geodetic_from_enu(m.X_enu[None])[0]
    R = frame.R_ecef_from_enu
    sig = lambda C: np.sqrt(np.diag(C)).tolist()  # noqa: E731
    return {"position": {"lat_deg": float(lat), "lon_deg": float(lon), "h_m": float(h),
                         "ecef_m": frame.ecef_from_enu(m.X_enu[None])[0].tolist(), "enu_m": m.X_enu.tolist()},
            "covariance_enu_m2": m.cov_enu.tolist(), "covariance_ecef_m2": (R @ m.cov_enu @ R.T).tolist(),
            "sigma_enu_m": sig(m.cov_enu), "sigma_pose_only_enu_m": sig(m.cov_pose),
            "sigma_pixel_only_enu_m": sig(m.cov_pixel), "sigma_dsm_only_enu_m": sig(m.cov_dsm),
            "range_m": m.range_m, "incidence_deg": m.incidence_deg, "slope_deg": m.slope_deg,
            "image_id": camera.image_id, "px": uv.tolist(), "sigma_px": sigma_px,
            "dsm": {"source": dsm.label, "heights": dsm.heights, "cell_m": dsm.cell_m, "sigma_m": sigma_dsm}}
