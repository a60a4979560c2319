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
from mri3d.terrain.column_store import ColumnStore, WorkMemory, run_sums, sorted_groups

QUANTUM_M = 1e-6  # fixed-point step of the position sums (metres)
QUANTA_PER_M = 1_000_000  # its inverse, an exact constant: q = rint(p * QUANTA_PER_M), one multiplication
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
    q = np.rint(values * QUANTA_PER_M)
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


def _pack_rows(rows: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """:func:`_pack` of (k, N) integer indices already known to be in range (one row per axis), into ``out``
    ((N,) int64) if given."""
    key = np.add(rows[0], _HALF, dtype=np.int64, out=out)
    for row in rows[1:]:
        key <<= _BITS
        key += row         # row + _HALF is in [0, 2**_BITS): adding it fills the low bits the shift cleared
        key += _HALF
    return key


def _unpack(key: np.ndarray, k: int) -> np.ndarray:
    out = np.empty((len(key), k), dtype=np.int64)
    for j in range(k - 1, -1, -1):
        out[:, j] = (key & _MASK) - _HALF
        key = key >> _BITS
    return out


CHUNK_POINTS = 1 << 20
"""Points a :class:`VoxelGrid` reduces at a time: its work memory is bounded whatever one ``add`` is given (the
per-voxel rows of one ``add`` are held until it returns). At most 2**23, so that a sum over one chunk's points
of residuals below ``voxel_q`` (<= 1e9) stays below 2**53, exact in float64."""

BLOCK_POINTS = 1 << 15
"""Points a chunk's elementwise steps take at a time, so that their intermediate rows stay in the processor's
cache (a (3, 32k) float64 block is 0.8 MB); the chunk-wide arrays are then written once, not once a step."""

DENSE_CELLS_PER_POINT = 16
"""A chunk whose bounding box has at most this many voxels per point is reduced with counting (bincount);
a sparser one by sorting its keys."""


class VoxelGrid:
    """Per voxel (cube of ``voxel_m``): mean position (e, n, z), mean colour and count.

    A point's voxel is ``floor(q / voxel_q)`` per axis, where ``q = rint((p - origin) * 10**6)`` is the
    position in whole micrometres that is summed and ``voxel_q = rint(voxel_m / QUANTUM_M)``: membership and
    sums use the same rounded position (the voxel edge is ``voxel_m`` to 1 um; a point within 0.5 um of an
    edge goes by its rounded position). Voxel edges lie on multiples of ``voxel_m`` from ``origin_enu``
    whatever the data, so every chunk, run and drive puts a point in the same voxel. (Open3D's
    ``voxel_down_sample`` anchors its grid at each cloud's minimum minus half a voxel instead: its count for
    the same points differs, most on flat ground lying near a voxel edge of one grid and mid-voxel in the
    other; bench/condense.py measures it.)

    Chunks of up to :data:`CHUNK_POINTS` are reduced on arrival, by counting (``np.bincount`` over the
    chunk's bounding box, when it is compact, as a drive's consecutive pairs are) or else by sorting; the
    per-voxel rows are merged by :class:`ColumnStore`.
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
        self._work = WorkMemory()   # up to ~230 bytes a point of one chunk (16 box cells a point included)
        # and 16 bytes a row of the largest merge, kept while the grid lives
        self._acc = ColumnStore(7, work=self._work)

    def add(self, points_enu: np.ndarray, rgb: np.ndarray) -> None:
        """Add (N, 3) ENU points (m) with their (N, 3) uint8 colours; refused whole if any is not finite."""
        p = _as_points(points_enu, finite_checked_later=True)
        c = _as_rgb(rgb, len(p))
        mark, step = self._acc.mark(), min(CHUNK_POINTS, 1 << 23)
        try:
            for start in range(0, len(p), step):
                self._reduce(p[start:start + step], c[start:start + step])
        except BaseException:
            self._acc.truncate(mark)     # a bad point anywhere: none of this call's rows are kept
            raise
        self._acc.merge_if_due()

    def _reduce(self, p: np.ndarray, c: np.ndarray) -> None:
        """One chunk's rows into the accumulator's store: its sorted unique voxel keys and (7, m) int64 sums.

        The arithmetic is float64 on whole numbers below 2**53 (micrometres, voxel indices < 2**20, residuals),
        which is exact: ``floor(q / voxel_q)`` of the correctly rounded quotient is the integer quotient,
        because a remainder's part 1 / voxel_q (>= 1e-9) is far above the spacing of float64 numbers near an
        index (2**20 * 2**-52).
        """
        n = len(p)
        if not n:
            return
        work = self._work
        idx, residual, lo, hi = self._voxel_indices(p, work)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):    # NaN and inf reach the extremes
            raise InputError("must be finite numbers", "points_enu")
        _check_index_range(lo, hi)   # and so |q| < 2**20 * voxel_q <= 2**50: every number here is exact
        lo, extent = lo.astype(np.int64), (hi - lo).astype(np.int64) + 1
        cells = int(extent[0]) * int(extent[1]) * int(extent[2])
        if cells > DENSE_CELLS_PER_POINT * n:
            self._reduce_by_sorting(idx, residual, c)
        else:
            self._reduce_by_counting(idx, residual, c, lo, extent)

    def _reduce_by_counting(self, idx: np.ndarray, residual: np.ndarray, c: np.ndarray, lo: np.ndarray,
                            extent: np.ndarray) -> None:
        """:meth:`_reduce` for a chunk whose bounding box (``extent`` voxels from ``lo``) is compact: each point's
        cell in the box, the occupied cells (ascending: ascending keys too), a slot per occupied cell, then the
        sums by bincount over the slots."""
        work, n = self._work, idx.shape[1]
        cells = int(extent[0]) * int(extent[1]) * int(extent[2])
        linear = _linear_cells(idx, lo, extent, work.get("linear", n, np.intp), work.get("block", BLOCK_POINTS, float))
        seen = work.get("seen", cells, np.bool_)
        seen.fill(False)
        seen[linear] = True
        occupied = np.flatnonzero(seen)         # ascending: ascending keys too (on bools: 7x faster than on ints)
        m = len(occupied)
        compact = work.get("compact", cells, np.intp)     # intp: np.bincount would copy any other index type
        compact[occupied] = work.arange(m)
        slot = np.take(compact, linear, out=work.get("slot", n, np.intp), mode="clip")   # linear < cells
        voxel = _cell_voxels(occupied, lo, extent, work.get("voxel", (3, m), np.int64))
        keys, sums = self._acc.reserve(m)
        weights = work.get("weights", n, np.float64)
        _count_and_residual_sums(slot, residual, m, self.voxel_q, sums[:4], weights)
        edge = work.get("edge", m, np.int64)
        for j in range(3):  # then each voxel's edge back: whole micrometres from the origin
            np.multiply(voxel[j], self.voxel_q, out=edge)
            edge *= sums[0]
            sums[1 + j] += edge
        _colour_sums(slot, c, m, int(sums[0].max()), sums[4:7], weights)
        _pack_rows(voxel, out=keys)

    def _voxel_indices(self, p: np.ndarray, work: WorkMemory) -> tuple[np.ndarray, ...]:
        """(3, n) voxel indices and (3, n) micrometres above the voxel's edge (float64, whole numbers) of the
        (n, 3) ENU points ``p``, and the (3,) least and greatest index, NaN if any point is NaN.

        ``q = rint((p - origin) * 10**6)``, index ``floor(q / voxel_q)``, residual ``q - index * voxel_q``,
        :data:`BLOCK_POINTS` points at a time: q stays in the cache and is never written out whole.
        """
        n = len(p)
        idx, residual = work.get("idx", (3, n), np.float64), work.get("residual", (3, n), np.float64)
        q_block = work.get("q_block", (3, BLOCK_POINTS), np.float64)
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        shift = self.origin_enu[:, None] if np.any(self.origin_enu) else None
        with np.errstate(invalid="ignore"):    # inf - inf: refused by the caller, from lo and hi
            for start in range(0, n, BLOCK_POINTS):
                block = slice(start, start + BLOCK_POINTS)
                k = len(p[block])
                self._block_indices(p[block], shift, q_block[:, :k], idx[:, block], residual[:, block], lo, hi)
        return idx, residual, lo, hi

    def _block_indices(self, p, shift, q, idx, residual, lo, hi) -> None:
        """:meth:`_voxel_indices` of one block: the (k, 3) points ``p`` into the (3, k) columns ``idx`` and
        ``residual``; ``q`` (3, k) is overwritten, ``lo`` and ``hi`` take in the block's extremes."""
        if shift is None:
            np.multiply(p.T, QUANTA_PER_M, out=q)
        else:
            np.subtract(p.T, shift, out=q)
            q *= QUANTA_PER_M
        np.rint(q, out=q)                                                 # whole um from the origin
        np.divide(q, self.voxel_q, out=idx)
        np.floor(idx, out=idx)                                            # voxel index (whole numbers)
        np.minimum(lo, idx.min(axis=1), out=lo)                           # (minimum, not fmin: NaN stays)
        np.maximum(hi, idx.max(axis=1), out=hi)
        np.multiply(idx, self.voxel_q, out=residual)
        np.subtract(q, residual, out=residual)                            # um above the voxel's edge

    def _reduce_by_sorting(self, idx: np.ndarray, residual: np.ndarray, c: np.ndarray) -> None:
        """:meth:`_reduce` for a chunk whose bounding box is too sparse to count in."""
        order, unique, starts = sorted_groups(_pack(idx.T.astype(np.int64)))
        n = idx.shape[1]
        keys, sums = self._acc.reserve(len(starts))
        keys[:] = unique
        sums[0] = np.diff(np.r_[starts, n])
        for j in range(3):
            q = np.multiply(idx[j], self.voxel_q).astype(np.int64)
            q += residual[j].astype(np.int64)                               # whole um from the origin
            sums[1 + j] = run_sums(np.take(q, order), starts)
            sums[4 + j] = run_sums(np.take(c[:, j].astype(np.int64), order), starts)

    def __len__(self) -> int:
        return len(self._acc.keys)

    def points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M, 3) mean ENU positions, (M, 3) uint8 mean colours, (M,) int64 counts; voxel-key order."""
        rows = self._acc.sums.T                            # (7, M): one contiguous row per sum
        count = rows[0]
        pos, rgb = np.empty((len(count), 3)), np.empty((len(count), 3), dtype=np.uint8)
        work = self._work.get("q_block", (3, BLOCK_POINTS), np.float64)
        for start in range(0, len(count), BLOCK_POINTS):  # a block at a time: the work rows stay in cache
            block = slice(start, start + BLOCK_POINTS)
            n = count[block]
            mean = work[:, :len(n)]
            np.divide(rows[1:4, block], n, out=mean)
            mean *= QUANTUM_M
            mean += self.origin_enu[:, None]
            pos[block] = mean.T
            # round half up: floor((2 sum + count) / (2 count)); float64 gives the integer quotient exactly (both
            # are whole numbers below 2**53 and a quotient that is not whole is >= 1 / (2 count) from the next one)
            np.multiply(rows[4:7, block], 2.0, out=mean)
            mean += n
            mean /= np.multiply(n, 2.0)
            rgb[block] = np.floor(mean, out=mean).T
        return pos, rgb, count.copy()


def _linear_cells(idx: np.ndarray, lo: np.ndarray, extent: np.ndarray, out: np.ndarray,
                  block: np.ndarray) -> np.ndarray:
    """``out`` (n,) intp: the row-major cell number in the box from ``lo`` (int64, 3) of ``extent`` cells of
    each (3, n) float voxel index (whole numbers): ((i - lo_0) * extent_1 + j - lo_1) * extent_2 + k - lo_2,
    with the corner's own number taken off at the end (float64 stays exact: every term is a whole number below
    2**53). Computed ``len(block)`` points at a time in ``block`` (float64, overwritten)."""
    corner = float((lo[0] * extent[1] + lo[1]) * extent[2] + lo[2])
    for start in range(0, idx.shape[1], len(block)):
        stop = min(start + len(block), idx.shape[1])
        work = block[:stop - start]
        np.multiply(idx[0, start:stop], float(extent[1]), out=work)
        work += idx[1, start:stop]
        work *= float(extent[2])
        work += idx[2, start:stop]
        work -= corner
        np.copyto(out[start:stop], work, casting="unsafe")
    return out


def _cell_voxels(cells: np.ndarray, lo: np.ndarray, extent: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``out`` (3, m) int64: the voxel indices of the row-major cell numbers ``cells`` of the box from ``lo``."""
    x, y, z = out
    np.divmod(cells, int(extent[1]) * int(extent[2]), out=(x, z))   # z: the cell within its plane
    np.divmod(z, int(extent[2]), out=(y, z))
    out += lo[:, None]
    return out


def _sums_in_one_bincount(slot: np.ndarray, columns: list, bits: int, m: int, out: np.ndarray,
                          weights: np.ndarray) -> None:
    """Per-slot int64 sums of whole-number ``columns`` (each (n,)) into the rows of ``out`` (len(columns), m),
    from one float64 bincount of ``columns[0] + columns[1] * 2**bits + ...``: exact when every slot's sum of
    every column is below ``2**bits`` and ``len(columns) * bits <= 52``, so that the packed sums stay below
    2**53 and split back. ``weights`` (n,) float64 is overwritten, :data:`BLOCK_POINTS` at a time (in cache)."""
    scale = float(1 << bits)
    for start in range(0, len(slot), BLOCK_POINTS):
        part = slice(start, start + BLOCK_POINTS)
        w = weights[part]
        np.multiply(columns[-1][part], scale, dtype=np.float64, out=w)
        for column in columns[-2:0:-1]:
            w += column[part]
            w *= scale
        w += columns[0][part]
    _split_packed(np.bincount(slot, weights=weights, minlength=m), bits, out)


def _split_packed(packed: np.ndarray, bits: int, out) -> None:
    """The k rows of ``out`` ((m,) int64 each): the k fields of ``bits`` bits of the float64 whole numbers
    ``packed``, lowest first (the last field takes all the bits above)."""
    high = out[-1]
    np.copyto(high, packed, casting="unsafe")
    for k in range(len(out) - 1):
        np.right_shift(high, bits * k, out=out[k])
        out[k] &= (1 << bits) - 1
    high >>= bits * (len(out) - 1)


_COUNT_BITS = 32
"""The count shares the up residuals' bincount, above their sum's 32 bits (a chunk's count of points, below
2**21, then keeps the packed sum below 2**53)."""


def _count_and_residual_sums(slot: np.ndarray, residual: np.ndarray, m: int, voxel_q: int, out: np.ndarray,
                             weights: np.ndarray) -> None:
    """Per-slot point count and sums of the (3, n) whole-micrometre residuals (each in [0, voxel_q)) into
    ``out`` (4, m) int64: count, east, north, up.

    float64 bincounts of whole numbers whose sums stay below 2**53 are exact. The up residuals carry the count:
    one bincount of ``residual_up + 2**32`` gives ``T = S + c * 2**32`` per slot (c points, up sum S), split
    into ``T >> 32`` and ``T & (2**32 - 1)``. If every split count c' has ``c' * voxel_q < 2**32``, the split is
    exact: (a) the float sum was exact, for an inexact one means ``T >= 2**53``, so ``c' >= 2**21``, so
    ``voxel_q < 2**11`` and then ``T < c * 2**32 + c * 2**11 < 2**53`` (c <= n < 2**21), a contradiction; (b) an
    exact T splits into ``c' = c + S // 2**32 >= c`` (a carry only adds), so ``S < c * voxel_q <= c' * voxel_q
    < 2**32``: no carry. Otherwise count and up are summed apart. East and north share one bincount when every
    sum is below 2**26 (the largest count times voxel_q: 671 points of a 10 cm voxel).
    """
    n = len(slot)
    if n < (1 << (53 - _COUNT_BITS)):
        for start in range(0, n, BLOCK_POINTS):
            part = slice(start, start + BLOCK_POINTS)
            np.add(residual[2, part], float(1 << _COUNT_BITS), out=weights[part])
        _split_packed(np.bincount(slot, weights=weights, minlength=m), _COUNT_BITS, [out[3], out[0]])
    split_ok = n < (1 << (53 - _COUNT_BITS)) and int(out[0].max()) * voxel_q < (1 << _COUNT_BITS)
    if not split_ok:
        out[0] = np.bincount(slot, minlength=m)
        out[3] = np.bincount(slot, weights=residual[2], minlength=m)
    if int(out[0].max()) * voxel_q < (1 << 26):
        _sums_in_one_bincount(slot, [residual[0], residual[1]], 26, m, out[1:3], weights)
    else:
        out[1] = np.bincount(slot, weights=residual[0], minlength=m)
        out[2] = np.bincount(slot, weights=residual[1], minlength=m)


def _colour_sums(slot: np.ndarray, c: np.ndarray, m: int, most: int, out: np.ndarray,
                 weights: np.ndarray) -> None:
    """Per-slot sums of the uint8 colours ``c`` (n, 3) into ``out`` (3, m) int64.

    All three share one float64 bincount below 2**17 / 256 = 512 points in a slot (``most``, the largest count
    of a slot: every sum then fits in 17 bits); red and green share one below 2**26 / 256 points (26 bits each)
    and blue has its own; beyond that each colour has its own (``weights`` (n,) float64 is a work array).
    """
    if most < (1 << 17) // 256:
        _sums_in_one_bincount(slot, [c[:, 0], c[:, 1], c[:, 2]], 17, m, out, weights)
        return
    if most < (1 << 26) // 256:
        _sums_in_one_bincount(slot, [c[:, 0], c[:, 1]], 26, m, out[0:2], weights)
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
        self._acc = ColumnStore(2, 1)  # count, sum of z in um; min z, max z

    def add(self, points_enu) -> None:
        """Add (N, 3) ENU points (m): one row each, merged in batches; refused whole if any is bad."""
        p = _as_points(points_enu)
        if not len(p):
            return
        mark = self._acc.mark()
        keys, (count, up_um, low, high) = self._acc.reserve(len(p))   # count, sum of up in um; min, max up
        try:
            keys[:] = _pack(np.floor(p[:, :2] / self.cell_m).astype(np.int64))   # (column east, row north)
            up_um[:] = _fixed(p[:, 2])
            count[:] = 1
            low.view(np.float64)[:] = p[:, 2]
            high[:] = low
        except BaseException:
            self._acc.truncate(mark)
            raise
        self._acc.merge_if_due()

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
