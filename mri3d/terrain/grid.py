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


def _as_points(points, field="points_enu", finite_checked_later=False) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"must be an (N, 3) array, got shape {p.shape}", field)
    if not finite_checked_later and not np.all(np.isfinite(p)):
        raise InputError("must be finite numbers", field)
    return p


def _as_rgb(rgb, n: int) -> np.ndarray:
    c = np.asarray(rgb)
    if c.shape != (n, 3):
        raise InputError(f"must be an ({n}, 3) array, got shape {c.shape}", "rgb")
    if c.dtype != np.uint8:
        if not np.issubdtype(c.dtype, np.integer) or c.min(initial=0) < 0 or c.max(initial=0) > 255:
            raise InputError("must be uint8 colours (0-255)", "rgb")
    return c if c.dtype == np.uint8 else c.astype(np.uint8)


def _fixed(values: np.ndarray) -> np.ndarray:
    """int64 micrometres; refuse values whose fixed-point form would overflow."""
    q = np.rint(values / QUANTUM_M)
    if q.size and np.abs(q).max() > 2.0**62:
        raise InputError("coordinate too far from the grid origin", "points_enu")
    return q.astype(np.int64)


def _check_index_range(lo, hi) -> None:
    if np.min(lo) < -_HALF or np.max(hi) >= _HALF:
        raise InputError("points span more than 2**20 cells from the grid origin", "points_enu")


def _pack(idx: np.ndarray) -> np.ndarray:
    """Pack (N, k) integer indices (|i| < 2**20) into one int64 per row."""
    if idx.size:
        _check_index_range(idx.min(), idx.max())
    return _pack_rows(idx.T)


def _pack_rows(rows: np.ndarray) -> np.ndarray:
    """:func:`_pack` of (k, N) integer indices already known to be in range (one row per axis)."""
    key = rows[0].astype(np.int64) + _HALF
    for row in rows[1:]:
        key <<= _BITS
        key |= row.astype(np.int64, copy=False) + _HALF
    return key


def _unpack(key: np.ndarray, k: int) -> np.ndarray:
    out = np.empty((len(key), k), dtype=np.int64)
    for j in range(k - 1, -1, -1):
        out[:, j] = (key & _MASK) - _HALF
        key = key >> _BITS
    return out


MERGE_MIN_ROWS = 1 << 22
"""Rows of added data held back before they are merged into the sorted accumulator (amortised: a merge also
waits until the held rows outnumber the merged ones, so a long drive is merged O(log n) times, not per chunk).
4 M rows are at most 235 MB held (7 int64 sums a row); 10 M drive points at 10 cm then merge once, at the end."""

CHUNK_POINTS = 1 << 20
"""Points a :class:`VoxelGrid` reduces at a time (bounded memory whatever one ``add`` is given)."""

DENSE_CELLS_PER_POINT = 16
"""A chunk whose bounding box has at most this many voxels per point is reduced with counting (bincount);
a sparser one by sorting its keys."""


def _run_sums(values: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """int64 sums of the runs of ``values`` (int64) that begin at ``starts`` (ascending, from 0), as
    ``np.add.reduceat`` gives them: differences of the running sum, exact because int64 arithmetic wraps modulo
    2**64 and each run's own sum fits in int64 (twice as fast as reduceat when most runs are one or two long)."""
    running = np.cumsum(values)
    ends = np.empty_like(starts)
    ends[:-1] = starts[1:] - 1
    ends[-1] = len(values) - 1
    out = running[ends]
    out[1:] -= running[ends[:-1]]
    return out


def _sorted_groups(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stable sort order, unique keys ascending, start of each key's run in the sorted order) of ``keys``."""
    order = np.argsort(keys, kind="stable")
    ordered = keys[order]
    starts = np.flatnonzero(np.r_[True, ordered[1:] != ordered[:-1]]) if len(keys) else np.zeros(0, np.int64)
    return order, ordered[starts], starts


class _SparseSums:
    """Sorted unique int64 keys with per-key int64 sums, float minima and maxima.

    Added rows (keys in any order, repeated or not) are held and merged in batches: one stable sort of the
    merged keys and the new ones (sorted runs: timsort merges them), then a reduction per key. Integer sums,
    minima and maxima do not depend on the order, so neither does the result.
    """

    def __init__(self, n_sum: int, n_ext: int = 0):
        self._keys = np.zeros(0, dtype=np.int64)
        self._columns = np.zeros((n_sum + 2 * n_ext, 0), dtype=np.int64)   # sums; then minima, maxima as
        self._n_sum, self._n_ext = n_sum, n_ext                              # float64 bits, one row each
        self._held: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]] = []
        self._held_rows = 0

    def add(self, keys, sums, ext=None, columns=False) -> None:
        """Rows to add: int64 ``keys`` (n,), int64 ``sums`` (n, n_sum) (or (n_sum, n) with ``columns``) and
        float ``ext`` (n, n_ext), each row's own minimum and maximum."""
        self._held.append((keys, sums if columns else sums.T, None if ext is None else np.asarray(ext, float).T))
        self._held_rows += len(keys)
        if self._held_rows > max(len(self._keys), MERGE_MIN_ROWS):
            self._merge()

    def _merge(self) -> None:
        if not self._held:
            return
        order, keys, starts = _sorted_groups(np.concatenate([self._keys, *(h[0] for h in self._held)]))
        merged = np.empty((len(self._columns), len(starts)), dtype=np.int64)
        n, e = self._n_sum, self._n_ext
        for j in range(n):   # one contiguous row at a time: gathers and reductions stay in cache-friendly order
            row = np.concatenate([self._columns[j], *(h[1][j] for h in self._held)])
            merged[j] = _run_sums(np.take(row, order), starts) if len(starts) else row   # int64: exact
        for j in range(e):
            for k, reduce in ((n + j, np.minimum), (n + e + j, np.maximum)):
                row = np.concatenate([self._columns[k].view(np.float64), *(h[2][j] for h in self._held)])
                merged[k] = (reduce.reduceat(np.take(row, order), starts) if len(starts) else row).view(np.int64)
        self._keys, self._columns = keys, merged
        self._held, self._held_rows = [], 0

    @property
    def keys(self) -> np.ndarray:
        self._merge()
        return self._keys

    @property
    def sums(self) -> np.ndarray:
        """(m, n_sum) int64 (a view of the column-major store)."""
        self._merge()
        return self._columns[:self._n_sum].T

    @property
    def mins(self) -> np.ndarray:
        self._merge()
        return self._columns[self._n_sum:self._n_sum + self._n_ext].view(np.float64).T

    @property
    def maxs(self) -> np.ndarray:
        self._merge()
        return self._columns[self._n_sum + self._n_ext:].view(np.float64).T


class VoxelGrid:
    """Per voxel (cube of ``voxel_m``): mean position (e, n, z), mean colour and count.

    A point's voxel is ``floor(q / voxel_q)`` per axis, where ``q = rint((p - origin) / QUANTUM_M)`` is the
    position in whole micrometres that is summed and ``voxel_q = rint(voxel_m / QUANTUM_M)``: membership and
    sums use the same rounded position (the voxel edge is ``voxel_m`` to 1 um; a point within 0.5 um of an
    edge goes by its rounded position). Voxel edges lie on multiples of ``voxel_m`` from ``origin_enu``
    whatever the data, so every chunk, run and drive puts a point in the same voxel. (Open3D's
    ``voxel_down_sample`` anchors its grid at each cloud's minimum minus half a voxel instead: its count for
    the same points differs, most on flat ground lying near a voxel edge of one grid and mid-voxel in the
    other; bench/condense.py measures it.)

    Chunks of up to :data:`CHUNK_POINTS` are reduced on arrival, by counting (``np.bincount`` over the
    chunk's bounding box, when it is compact, as a drive's consecutive pairs are) or else by sorting; the
    per-voxel rows are merged by :class:`_SparseSums`.
    """

    def __init__(self, voxel_m: float, origin_enu=(0.0, 0.0, 0.0)):
        if not (np.isfinite(voxel_m) and QUANTUM_M <= voxel_m <= 1000.0):
            raise InputError(f"must be a number of metres between {QUANTUM_M:g} and 1000", "voxel_m")
        self.voxel_m = float(voxel_m)
        self.voxel_q = int(round(self.voxel_m / QUANTUM_M))
        self.origin_enu = np.asarray(origin_enu, dtype=float).reshape(3)
        if not np.all(np.isfinite(self.origin_enu)):
            raise InputError("must be finite numbers", "origin_enu")
        # columns: count, sum of (e, n, z) - origin in um, sum of r, g, b
        self._acc = _SparseSums(7)

    def add(self, points_enu: np.ndarray, rgb: np.ndarray) -> None:
        """Add (N, 3) ENU points (m) with their (N, 3) uint8 colours; refused whole if any is not finite."""
        p = _as_points(points_enu, finite_checked_later=True)
        c = _as_rgb(rgb, len(p))
        reduced = [self._reduce(p[start:start + CHUNK_POINTS], c[start:start + CHUNK_POINTS])
                   for start in range(0, len(p), CHUNK_POINTS)]   # all checked before any is added
        for keys, sums in reduced:
            self._acc.add(keys, sums, columns=True)

    def _reduce(self, p: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(sorted unique voxel keys, (7, m) int64 sums) of one chunk.

        The arithmetic is float64 on whole numbers below 2**53 (micrometres, voxel indices < 2**20, residuals),
        which is exact: ``floor(q / voxel_q)`` of the correctly rounded quotient is the integer quotient,
        because a remainder's part 1 / voxel_q (>= 1e-9) is far above the spacing of float64 numbers near an
        index (2**20 * 2**-52).
        """
        n = len(p)
        if not n:
            return np.zeros(0, np.int64), np.zeros((7, 0), np.int64)
        q = np.empty((3, n))                                              # one contiguous row per axis
        if np.any(self.origin_enu):
            np.subtract(p.T, self.origin_enu[:, None], out=q)
            q /= QUANTUM_M
        else:
            np.divide(p.T, QUANTUM_M, out=q)
        np.rint(q, out=q)                                                 # whole um from the origin
        idx = np.divide(q, self.voxel_q)
        np.floor(idx, out=idx)                                            # voxel index (whole numbers)
        lo, hi = idx.min(axis=1), idx.max(axis=1)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):    # NaN and inf reach the extremes
            raise InputError("must be finite numbers", "points_enu")
        _check_index_range(lo, hi)   # and so |q| < 2**20 * voxel_q <= 2**50: every number here is exact
        residual = np.multiply(idx, self.voxel_q)
        np.subtract(q, residual, out=residual)                            # um above the voxel's edge
        lo, extent = lo.astype(np.int64), (hi - lo).astype(np.int64) + 1
        cells = int(extent[0]) * int(extent[1]) * int(extent[2])
        if cells > DENSE_CELLS_PER_POINT * n:
            order, keys, starts = _sorted_groups(_pack(idx.T.astype(np.int64)))
            sums = np.empty((7, len(starts)), dtype=np.int64)
            sums[0] = np.diff(np.r_[starts, n])
            for j in range(3):
                sums[1 + j] = _run_sums(np.take(q[j].astype(np.int64), order), starts)
                sums[4 + j] = _run_sums(np.take(c[:, j].astype(np.int64), order), starts)
            return keys, sums
        linear = _linear_cells(idx, lo, extent)
        count = np.bincount(linear, minlength=cells)
        occupied = np.flatnonzero(count > 0)    # ascending: ascending keys too (on bools: 7x faster than on ints)
        m = len(occupied)
        compact = np.empty(cells, dtype=np.int32 if m < 2 ** 31 else np.int64)
        compact[occupied] = np.arange(m)
        slot = compact[linear]
        voxel = _cell_voxels(occupied, lo, extent)
        sums = np.empty((7, m), dtype=np.int64)
        sums[0] = count[occupied]
        most = int(sums[0].max())
        _residual_sums(slot, residual, m, most * self.voxel_q, sums[1:4])
        for j in range(3):  # then each voxel's edge back: whole micrometres from the origin
            sums[1 + j] += sums[0] * (voxel[j] * self.voxel_q)
        _colour_sums(slot, c, m, most, sums[4:7])
        return _pack_rows(voxel), sums

    def __len__(self) -> int:
        return len(self._acc.keys)

    def points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M, 3) mean ENU positions, (M, 3) uint8 mean colours, (M,) int64 counts; voxel-key order."""
        rows = self._acc.sums.T                            # (7, M): one contiguous row per sum
        count = rows[0]
        pos = np.empty((len(count), 3))
        for j in range(3):
            np.divide(rows[1 + j], count, out=pos[:, j])
        pos *= QUANTUM_M
        pos += self.origin_enu
        # round half up: floor((2 sum + count) / (2 count)); float64 gives the integer quotient exactly (both
        # are whole numbers below 2**53 and a quotient that is not whole is >= 1 / (2 count) from the next one)
        twice, mean = np.multiply(count, 2.0), np.empty(len(count))
        rgb = np.empty((len(count), 3), dtype=np.uint8)
        for j in range(3):
            np.multiply(rows[4 + j], 2.0, out=mean)
            mean += count
            mean /= twice
            rgb[:, j] = np.floor(mean, out=mean)
        return pos, rgb, count.copy()


def _linear_cells(idx: np.ndarray, lo: np.ndarray, extent: np.ndarray) -> np.ndarray:
    """int64 row-major cell number in the box from ``lo`` (int64, 3) of ``extent`` cells of each (3, n) float
    voxel index (whole numbers): ((i - lo_0) * extent_1 + j - lo_1) * extent_2 + k - lo_2, with the corner's own
    number taken off at the end (float64 stays exact: every term is a whole number below 2**53)."""
    corner = float((lo[0] * extent[1] + lo[1]) * extent[2] + lo[2])
    linear = np.multiply(idx[0], float(extent[1]))
    linear += idx[1]
    linear *= float(extent[2])
    linear += idx[2]
    linear -= corner
    return linear.astype(np.int64)


def _cell_voxels(cells: np.ndarray, lo: np.ndarray, extent: np.ndarray) -> np.ndarray:
    """(3, m) int64 voxel indices of the row-major cell numbers ``cells`` of the box from ``lo``."""
    plane = int(extent[1]) * int(extent[2])
    x = cells // plane
    rest = cells - x * plane
    y = rest // int(extent[2])
    z = rest - y * int(extent[2])
    x += lo[0]
    y += lo[1]
    z += lo[2]
    return np.stack([x, y, z])


def _sums_in_one_bincount(slot: np.ndarray, columns: list, bits: int, m: int) -> list[np.ndarray]:
    """Per-slot int64 sums of whole-number ``columns`` (each (n,)) from one float64 bincount of
    ``columns[0] + columns[1] * 2**bits + ...``: exact when every slot's sum of every column is below
    ``2**bits`` and ``len(columns) * bits <= 52``, so that the packed sums stay below 2**53 and split back."""
    scale = float(1 << bits)
    weights = np.multiply(columns[-1], scale, dtype=np.float64)
    for column in columns[-2:0:-1]:
        weights += column
        weights *= scale
    weights += columns[0]
    packed = np.bincount(slot, weights=weights, minlength=m).astype(np.int64)
    low = (1 << bits) - 1
    return [(packed >> (bits * k)) & low for k in range(len(columns) - 1)] + [packed >> (bits * (len(columns) - 1))]


def _residual_sums(slot: np.ndarray, residual: np.ndarray, m: int, bound: int, out: np.ndarray) -> None:
    """Per-slot sums of the (3, n) whole-micrometre residuals (each in [0, voxel_q)) into ``out`` (3, m) int64.

    float64 bincounts of whole numbers whose sums stay below 2**53 are exact. East and north share one when
    every sum is below 2**26 (``bound``: the largest count of a slot times voxel_q, 671 points of a 10 cm voxel).
    """
    if bound < (1 << 26):
        out[0], out[1] = _sums_in_one_bincount(slot, [residual[0], residual[1]], 26, m)
    else:
        out[0] = np.bincount(slot, weights=residual[0], minlength=m)
        out[1] = np.bincount(slot, weights=residual[1], minlength=m)
    out[2] = np.bincount(slot, weights=residual[2], minlength=m)


def _colour_sums(slot: np.ndarray, c: np.ndarray, m: int, most: int, out: np.ndarray) -> None:
    """Per-slot sums of the uint8 colours ``c`` (n, 3) into ``out`` (3, m) int64.

    All three share one float64 bincount below 2**17 / 256 = 512 points in a slot (``most``, the largest count
    of a slot: every sum then fits in 17 bits); red and green share one below 2**26 / 256 points (26 bits each)
    and blue has its own; beyond that each colour has its own.
    """
    if most < (1 << 17) // 256:
        out[0], out[1], out[2] = _sums_in_one_bincount(slot, [c[:, 0], c[:, 1], c[:, 2]], 17, m)
        return
    if most < (1 << 26) // 256:
        out[0], out[1] = _sums_in_one_bincount(slot, [c[:, 0], c[:, 1]], 26, m)
    else:
        out[0] = np.bincount(slot, weights=c[:, 0], minlength=m)
        out[1] = np.bincount(slot, weights=c[:, 1], minlength=m)
    out[2] = np.bincount(slot, weights=c[:, 2], minlength=m)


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
        n = np.r_[np.full(33, north), north - t * rows * cell, np.full(33, north - rows * cell),
                  north - t * rows * cell]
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
