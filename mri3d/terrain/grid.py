"""Massive coloured clouds condensed into grids (Rovira-Mas section 8), chunk by chunk.

Neither accumulator ever holds the points: each keeps one row per occupied
voxel / cell (sorted packed int64 keys with running sums), so memory grows
with the occupied area, not with the number of points.

Exactness. Float sums depend on the order of addition, so a chunked sum would
differ from the all-at-once sum in the last bits. Positions and heights are
therefore summed as int64 fixed point in micrometres (``QUANTUM_M``): the
sums - and so the means - are bit-identical whatever the chunking or order.
The price is a 0.5 um rounding of each input coordinate, a thousand times
below the 1 mm LAS scale; the limit is |sum| < 9.2e12 m per voxel (e.g. ten
million points 900 km from the grid origin). Colours are summed exactly as
integers; the mean colour is rounded half up to uint8. Min and max are exact.

Frames: inputs are ENU metres (DESIGN.md). ``ElevationGrid`` cells are
aligned on multiples of ``cell_m`` from the ENU origin, so the cell a point
falls in never depends on which chunk came first; rasters run north -> south.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from mri3d.errors import InputError

QUANTUM_M = 1e-6  # fixed-point step of the position sums (metres)
_BITS = 21  # per packed voxel index: |index| < 2**20
_HALF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def _as_points(points, field="points_enu") -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"must be an (N, 3) array, got shape {p.shape}", field)
    if not np.all(np.isfinite(p)):
        raise InputError("must be finite numbers", field)
    return p


def _as_rgb(rgb, n: int) -> np.ndarray:
    c = np.asarray(rgb)
    if c.shape != (n, 3):
        raise InputError(f"must be an ({n}, 3) array, got shape {c.shape}", "rgb")
    if c.dtype != np.uint8:
        if not np.issubdtype(c.dtype, np.integer) or c.min(initial=0) < 0 or c.max(initial=0) > 255:
            raise InputError("must be uint8 colours (0-255)", "rgb")
    return c.astype(np.uint8)


def _fixed(values: np.ndarray) -> np.ndarray:
    """int64 micrometres; refuse values whose fixed-point form would overflow."""
    q = np.rint(values / QUANTUM_M)
    if q.size and np.abs(q).max() > 2.0**62:
        raise InputError("coordinate too far from the grid origin", "points_enu")
    return q.astype(np.int64)


def _pack(idx: np.ndarray) -> np.ndarray:
    """Pack (N, k) integer indices (|i| < 2**20) into one int64 per row."""
    if idx.size and (idx.min() < -_HALF or idx.max() >= _HALF):
        raise InputError("points span more than 2**20 cells from the grid origin", "points_enu")
    key = np.zeros(len(idx), dtype=np.int64)
    for j in range(idx.shape[1]):
        key = (key << _BITS) | (idx[:, j].astype(np.int64) + _HALF)
    return key


def _unpack(key: np.ndarray, k: int) -> np.ndarray:
    out = np.empty((len(key), k), dtype=np.int64)
    for j in range(k - 1, -1, -1):
        out[:, j] = (key & _MASK) - _HALF
        key = key >> _BITS
    return out


class _SparseSums:
    """Sorted unique int64 keys with per-key int64 sums, float minima and maxima."""

    def __init__(self, n_sum: int, n_ext: int = 0):
        self.keys = np.zeros(0, dtype=np.int64)
        self.sums = np.zeros((0, n_sum), dtype=np.int64)
        self.mins = np.zeros((0, n_ext))
        self.maxs = np.zeros((0, n_ext))

    def add(self, keys, sums, ext=None) -> None:
        keys = np.concatenate([self.keys, keys])
        sums = np.concatenate([self.sums, sums])
        order = np.argsort(keys, kind="stable")
        keys = keys[order]
        starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
        self.keys = keys[starts]
        self.sums = np.add.reduceat(sums[order], starts, axis=0)  # int64: exact
        if ext is not None:
            mins = np.concatenate([self.mins, ext])[order]
            maxs = np.concatenate([self.maxs, ext])[order]
            self.mins = np.minimum.reduceat(mins, starts, axis=0)
            self.maxs = np.maximum.reduceat(maxs, starts, axis=0)


class VoxelGrid:
    """Per voxel (cube of ``voxel_m``): mean position (e, n, z), mean colour and count."""

    def __init__(self, voxel_m: float, origin_enu=(0.0, 0.0, 0.0)):
        if not (np.isfinite(voxel_m) and voxel_m > 0):
            raise InputError("must be a positive number of metres", "voxel_m")
        self.voxel_m = float(voxel_m)
        self.origin_enu = np.asarray(origin_enu, dtype=float).reshape(3)
        # columns: count, sum of (e, n, z) - origin in um, sum of r, g, b
        self._acc = _SparseSums(7)

    def add(self, points_enu: np.ndarray, rgb: np.ndarray) -> None:
        p = _as_points(points_enu)
        c = _as_rgb(rgb, len(p))
        if not len(p):
            return
        rel = p - self.origin_enu
        keys = _pack(np.floor(rel / self.voxel_m).astype(np.int64))
        sums = np.column_stack([np.ones(len(p), np.int64), _fixed(rel), c.astype(np.int64)])
        self._acc.add(keys, sums)

    def __len__(self) -> int:
        return len(self._acc.keys)

    def points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M, 3) mean ENU positions, (M, 3) uint8 mean colours, (M,) int64 counts; voxel-key order."""
        s = self._acc.sums
        count = s[:, 0]
        pos = self.origin_enu + (s[:, 1:4] / count[:, None]) * QUANTUM_M
        rgb = ((2 * s[:, 4:7] + count[:, None]) // (2 * count[:, None])).astype(np.uint8)
        return pos, rgb, count.copy()


class ElevationGrid:
    """Per horizontal ENU cell of ``cell_m``: min, max, mean up (z) and count; bounds grow with the data."""

    def __init__(self, cell_m: float):
        if not (np.isfinite(cell_m) and cell_m > 0):
            raise InputError("must be a positive number of metres", "cell_m")
        self.cell_m = float(cell_m)
        self._acc = _SparseSums(2, 1)  # count, sum of z in um; min z, max z

    def add(self, points_enu) -> None:
        p = _as_points(points_enu)
        if not len(p):
            return
        ij = np.floor(p[:, :2] / self.cell_m).astype(np.int64)  # (column east, row north) indices
        sums = np.column_stack([np.ones(len(p), np.int64), _fixed(p[:, 2])])
        self._acc.add(_pack(ij), sums, p[:, 2:3])

    def __len__(self) -> int:
        return len(self._acc.keys)

    def rasters(self) -> dict:
        """'min', 'max', 'mean' (float64, NaN where empty), 'count' (int64), rows north -> south.

        'transform' is (west_m, north_m, cell_m): the ENU east of the left edge
        and north of the top edge; cell (row r, column c) covers
        east in [west + c*cell, west + (c+1)*cell), north in (north - (r+1)*cell, north - r*cell].
        """
        if not len(self):
            raise InputError("no points have been added", "grid")
        ij = _unpack(self._acc.keys, 2)
        i0, j0 = ij[:, 0].min(), ij[:, 1].min()
        i1, j1 = ij[:, 0].max(), ij[:, 1].max()
        shape = (int(j1 - j0 + 1), int(i1 - i0 + 1))
        rows, cols = j1 - ij[:, 1], ij[:, 0] - i0
        count = np.zeros(shape, dtype=np.int64)
        out = {k: np.full(shape, np.nan) for k in ("min", "max", "mean")}
        s = self._acc.sums
        count[rows, cols] = s[:, 0]
        out["mean"][rows, cols] = (s[:, 1] / s[:, 0]) * QUANTUM_M
        out["min"][rows, cols] = self._acc.mins[:, 0]
        out["max"][rows, cols] = self._acc.maxs[:, 0]
        out["count"] = count
        out["transform"] = (float(i0 * self.cell_m), float((j1 + 1) * self.cell_m), self.cell_m)
        return out


# --- GeoTIFF ---------------------------------------------------------------------------------------

def local_tmerc(frame) -> str:
    """The PROJ string of the local transverse Mercator centred at the frame origin.

    Its (x, y) equal ENU (e, n) of points on the tangent plane (z = 0) to
    within 1 mm out to 3 km from the origin (measured: 0.3 mm at 3 km, 1.2 mm
    at 5 km, 8.5 mm at 10 km for an origin at 49 N, 115 m; tested). The
    residual grows as d^3/R^2, by about h_0 (1/M - 1/N) d (the tangent plane's
    scale differs north-south from east-west: 0.75 mm/km at 2000 m, 33 S),
    and with a point's own height z as z*d/R, because ENU verticals are not
    ellipsoid normals away from the origin (8 mm at z = 50 m, d = 1 km): a
    cell's footprint is exact to mm, a point far above the plane is not.
    The scale factor is not 1 but (R + h_0)/R, the ratio of distances on the
    tangent plane at the origin's height h_0 to distances on the ellipsoid
    (with k = 1 the difference would be h_0/R: 18 mm per km at 115 m); it is
    measured through pyproj, not from a hand-written radius formula.
    """
    return _local_tmerc(frame.lat_deg, frame.lon_deg, frame.h_m)


@lru_cache(maxsize=32)
def _local_tmerc(lat_deg: float, lon_deg: float, h_m: float) -> str:
    from pyproj import Transformer

    from mri3d.frames.geodesy import LocalFrame

    def text(k):
        return (f"+proj=tmerc +lat_0={lat_deg!r} +lon_0={lon_deg!r} +k={k!r} "
                "+x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs +type=crs")

    frame = LocalFrame(lat_deg, lon_deg, h_m)
    d = 100.0
    probe = np.array([[d, 0, 0], [0, d, 0], [-d, 0, 0], [0, -d, 0]], float)
    g = frame.geodetic_from_enu(probe)
    x, y = Transformer.from_crs("EPSG:4979", text(1.0), always_xy=True).transform(g[:, 1], g[:, 0])
    k = float(np.mean(d / np.hypot(x, y)))
    return text(float(f"{k:.12f}"))


def _statistic(grid: ElevationGrid, statistic: str) -> tuple[np.ndarray, tuple]:
    if statistic not in ("min", "max", "mean", "count"):
        raise InputError("must be one of 'min', 'max', 'mean', 'count'", "statistic")
    r = grid.rasters()
    values = r[statistic].astype(float)
    if statistic == "count":
        values[values == 0] = np.nan
    return values, r["transform"]


def write_geotiff(path, grid: ElevationGrid, frame, crs: str | None = None, statistic: str = "mean") -> Path:
    """One float32 band (nodata NaN) of ``statistic`` from ``grid``; returns the path.

    crs None: the ENU raster as it is, labelled with the local tmerc CRS of
    :func:`local_tmerc` (PROJ's topocentric is not a valid GeoTIFF CRS); pixel
    edges are the ENU edges, values are ENU up in metres (not ellipsoidal
    heights: they differ by about d^2/2R, 8 cm at 1 km).

    crs given (a projected CRS in metres, e.g. EPSG:32632): a new north-up grid
    with the same cell size, snapped to multiples of it, covering the
    transformed ENU bounds. Method: each output cell centre goes through
    pyproj to geodetic (at the frame origin's height) and into ENU; the
    value of the ENU cell it lands in is taken (nearest neighbour, no
    interpolation, so min/max/count stay true values); heights are then
    converted: the ENU point (e, n, value) -> geodetic -> the CRS's z (for a
    2D CRS the WGS 84 ellipsoidal height).
    """
    import rasterio
    from rasterio.crs import CRS as RioCRS
    from rasterio.transform import from_origin

    from mri3d.frames.geodesy import crs_from_geodetic, geodetic_from_crs, parse_crs

    values, (west, north, cell) = _statistic(grid, statistic)
    path = Path(path)
    if crs is None:
        out, transform = values, from_origin(west, north, cell, cell)
        out_crs = RioCRS.from_proj4(local_tmerc(frame).replace(" +type=crs", ""))
        desc = f"{statistic} ENU up (m), local tmerc at {frame.lat_deg}, {frame.lon_deg}" if statistic != "count" \
            else "count of points"
    else:
        dst = parse_crs(crs)
        if not dst.is_projected or dst.axis_info[0].unit_name not in ("metre", "meter"):
            raise InputError("write_geotiff resamples only into projected CRSs in metres", "crs")
        rows, cols = values.shape
        # the ENU raster's outline, densely sampled, into the target CRS
        t = np.linspace(0.0, 1.0, 33)
        e = np.r_[west + t * cols * cell, np.full(33, west + cols * cell), west + t * cols * cell, np.full(33, west)]
        n = np.r_[np.full(33, north), north - t * rows * cell, np.full(33, north - rows * cell), north - t * rows * cell]
        geo = frame.geodetic_from_enu(np.column_stack([e, n, np.zeros_like(e)]))
        xy = crs_from_geodetic(crs, geo[:, 0], geo[:, 1], geo[:, 2])
        x0, x1 = np.floor(xy[:, 0].min() / cell) * cell, np.ceil(xy[:, 0].max() / cell) * cell
        y0, y1 = np.floor(xy[:, 1].min() / cell) * cell, np.ceil(xy[:, 1].max() / cell) * cell
        ncol, nrow = int(round((x1 - x0) / cell)), int(round((y1 - y0) / cell))
        cx, cy = np.meshgrid(x0 + (np.arange(ncol) + 0.5) * cell, y1 - (np.arange(nrow) + 0.5) * cell)
        cx, cy = cx.ravel(), cy.ravel()
        g = geodetic_from_crs(crs, np.column_stack([cx, cy, np.full(cx.size, frame.h_m)]))
        enu = frame.enu_from_geodetic(g[:, 0], g[:, 1], g[:, 2])
        c = np.floor((enu[:, 0] - west) / cell).astype(np.int64)
        r = np.floor((north - enu[:, 1]) / cell).astype(np.int64)
        inside = (c >= 0) & (c < cols) & (r >= 0) & (r < rows)
        sample = np.full(cx.size, np.nan)
        sample[inside] = values[r[inside], c[inside]]
        if statistic != "count":
            ok = np.isfinite(sample)
            pts = np.column_stack([enu[ok, 0], enu[ok, 1], sample[ok]])
            if len(pts):
                g2 = frame.geodetic_from_enu(pts)
                sample[ok] = crs_from_geodetic(crs, g2[:, 0], g2[:, 1], g2[:, 2])[:, 2]
        out = sample.reshape(nrow, ncol)
        transform = from_origin(x0, y1, cell, cell)
        out_crs = RioCRS.from_wkt(dst.to_wkt())
        desc = f"{statistic} height (m, ellipsoidal unless {crs} is vertical)" if statistic != "count" \
            else "count of points"
    profile = dict(driver="GTiff", height=out.shape[0], width=out.shape[1], count=1, dtype="float32",
                   crs=out_crs, transform=transform, nodata=np.nan, compress="deflate")
    with rasterio.open(path, "w", **profile) as dst_ds:
        dst_ds.write(out.astype(np.float32), 1)
        dst_ds.set_band_description(1, desc)
    return path
