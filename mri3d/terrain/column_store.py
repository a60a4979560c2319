"""Per-key sums, minima and maxima in one column store, merged in place: the accumulator behind the grids.

A :class:`ColumnStore` holds sorted unique int64 keys and, per key, int64 sums and float64 minima and maxima,
one contiguous row per column. Callers reserve rows at its end, fill them, and the store merges them in
batches (a stable sort of all keys, then a reduction per key written back over its first places). Integer
sums, minima and maxima do not depend on the order, so neither does the result.

The work memory (:class:`WorkMemory`) and the store itself come from :func:`huge_page_empty`: on the 2-core VM
the condense is measured on, first touching fresh memory costs about as much as the arithmetic, so memory is
kept and reused rather than made anew (README, "Condensing against Open3D").
"""

from __future__ import annotations

import mmap

import numpy as np

from mri3d.errors import StorageError

MERGE_MIN_ROWS = 1 << 22
"""Rows of added data held back before they are merged into the sorted accumulator (amortised: a merge also
waits until the held rows outnumber the merged ones, so a long drive is merged O(log n) times, not per chunk).
4 M rows are 268 MB (a key and 7 int64 sums a row); 10 M drive points at 10 cm then merge once, at the end.
The grids check after each whole ``add``: the rows of one ``add`` are all held until it returns."""

RESERVE_ROWS = 2 * MERGE_MIN_ROWS
"""Rows of address space a store takes at its first row (8 M rows: 512 MB for a voxel grid's 8 int64 rows),
of which only the pages written become memory."""

def run_sums(values: np.ndarray, starts: np.ndarray, out: np.ndarray | None = None, overwrite: bool = False,
              ends: np.ndarray | None = None, work: np.ndarray | None = None) -> np.ndarray:
    """int64 sums of the runs of ``values`` (int64) that begin at ``starts`` (ascending, from 0), as
    ``np.add.reduceat`` gives them: differences of the running sum, exact because int64 arithmetic wraps modulo
    2**64 and each run's own sum fits in int64 (twice as fast as reduceat when most runs are one or two long).
    ``overwrite`` lets the running sum take the place of ``values``; ``out`` (len(starts),) receives the sums;
    ``ends`` is :func:`run_ends` of the runs, if the caller has it; ``work`` (>= len(starts),) int64, if given,
    is overwritten."""
    running = np.cumsum(values, out=values if overwrite else None)
    ends = run_ends(starts, len(values)) if ends is None else ends
    at_ends = np.take(running, ends, out=None if work is None else work[:len(ends)], mode="clip")   # in range
    out = np.empty_like(at_ends) if out is None else out
    out[0] = at_ends[0]
    np.subtract(at_ends[1:], at_ends[:-1], out=out[1:])
    return out


def run_ends(starts: np.ndarray, n: int) -> np.ndarray:
    """The last index of each run of ``n`` values whose runs begin at ``starts``."""
    ends = np.empty_like(starts)
    ends[:-1] = starts[1:] - 1
    ends[-1] = n - 1
    return ends


class WorkMemory:
    """Work memory kept from one chunk to the next: named byte buffers, grown when a chunk needs more.

    Fresh memory costs its page faults on first touch; on the 2-core VM the condense is measured on, they cost
    about as much as the arithmetic. So each chunk writes into the same memory, and a merge of the per-chunk
    sums borrows the same buffers (under the same names) for its own work rows: nothing else is in them then."""

    def __init__(self):
        self._buffers: dict[str, np.ndarray] = {}

    def get(self, name: str, shape, dtype) -> np.ndarray:
        """A C-contiguous array of ``shape`` and ``dtype`` (contents undefined) over buffer ``name``."""
        dtype = np.dtype(dtype)
        nbytes = int(np.prod(shape)) * dtype.itemsize
        held = self._buffers.get(name)
        if held is None or held.nbytes < nbytes:
            held = self._buffers[name] = huge_page_empty(max(nbytes, 8), np.uint8)
        return held[:nbytes].view(dtype).reshape(shape)

    def arange(self, m: int) -> np.ndarray:
        """0, 1, ..., m - 1 (intp; read only by the caller), built once for the largest m asked."""
        held = self._buffers.get("arange")
        if held is None or len(held) < m:
            held = self._buffers["arange"] = np.arange(max(m, 2 * len(held) if held is not None else m))
        return held[:m]


_HUGE_PAGE = 2 << 20  # bytes


def huge_page_empty(shape, dtype) -> np.ndarray:
    """``np.empty(shape, dtype)``, but from 4 MB on in its own anonymous mapping, starting on a 2 MB edge and
    marked for transparent huge pages where the kernel has them (Linux). glibc serves arrays up to 32 MB from
    its heap, in 4 KB pages it trims and faults in again as arrays come and go (numpy's own huge-page advice
    then covers only the 2 MB-aligned middle of each); a mapping of its own keeps its pages while the array
    lives, and 2 MB pages fault 512 times less often."""
    dtype = np.dtype(dtype)
    size = int(np.prod(shape))
    nbytes = size * dtype.itemsize
    if nbytes < (4 << 20) or not hasattr(mmap, "MADV_HUGEPAGE"):
        return np.empty(shape, dtype)
    region = mmap.mmap(-1, nbytes + _HUGE_PAGE, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    try:
        region.madvise(mmap.MADV_HUGEPAGE)
    except OSError:          # a kernel without transparent huge pages: plain pages, the same array
        pass
    whole = np.frombuffer(region, dtype=np.uint8)
    skip = -whole.ctypes.data % _HUGE_PAGE            # start on a huge page's edge
    return whole[skip:skip + nbytes].view(dtype).reshape(shape)


def sorted_groups(keys: np.ndarray, work: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stable sort order, unique keys ascending, start of each key's run in the sorted order) of ``keys``;
    ``work`` (len(keys),) int64, if given, is overwritten."""
    order = np.argsort(keys, kind="stable")
    if not len(keys):
        return order, keys, np.zeros(0, np.intp)
    ordered = np.take(keys, order, out=work, mode="clip")               # order is a permutation: in range
    new_run = np.empty(len(keys), np.bool_)
    new_run[0] = True
    np.not_equal(ordered[1:], ordered[:-1], out=new_run[1:])
    starts = np.flatnonzero(new_run)
    return order, ordered[starts], starts


class ColumnStore:
    """Sorted unique int64 keys with per-key int64 sums, float minima and maxima, in one column store.

    The store is one (1 + columns, capacity) int64 array: row 0 the keys, then the sums, then minima and
    maxima as float64 bits. Its first ``merged`` places hold sorted unique keys; rows added since (keys in any
    order, repeated or not) follow them, and are merged in batches: one stable sort of all the keys (sorted runs:
    timsort merges them), then a reduction per key, written back over the store's own first places. Integer
    sums, minima and maxima do not depend on the order, so neither does the result.

    The capacity is reserved ahead (:data:`RESERVE_ROWS`; a mapping's untouched pages cost nothing) and doubled
    when it runs out, so rows are written in once and merged in place: no per-chunk arrays, no concatenation, no
    fresh merged array (the sort's order and the minima and maxima's reductions are still new arrays).

    A merge cut short (an exception or an interrupt inside it) has overwritten part of the store: the
    accumulator then refuses every further use instead of giving wrong sums.
    """

    def __init__(self, n_sum: int, n_ext: int = 0, work: WorkMemory | None = None):
        self._work = WorkMemory() if work is None else work   # work rows of a merge
        self._n_sum, self._n_ext = n_sum, n_ext
        self._store = np.zeros((1 + n_sum + 2 * n_ext, 0), dtype=np.int64)
        self._merged = self._used = 0
        self._broken = False

    def _check(self) -> None:
        if self._broken:
            raise StorageError("an interrupted merge left this grid's sums incomplete: build the grid again",
                               "grid")

    def reserve(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Views of ``k`` new rows at the end of the store for the caller to fill: (k,) int64 keys and
        (columns, k) int64 values (sums, then minima and maxima as float64 bits)."""
        self._check()
        if self._used + k > self._store.shape[1]:
            self._grow(self._used + k)
        start, self._used = self._used, self._used + k
        return self._store[0, start:self._used], self._store[1:, start:self._used]

    def mark(self) -> int:
        """The number of rows now, for :meth:`truncate`."""
        return self._used

    def truncate(self, mark: int) -> None:
        """Forget the rows reserved since :meth:`mark` gave ``mark`` (no merge may have run since)."""
        if mark < self._merged:
            raise RuntimeError("a merge ran after the mark: the rows since cannot be told apart")
        self._used = mark

    def merge_if_due(self) -> None:
        """Merge once the held rows outnumber the merged ones and :data:`MERGE_MIN_ROWS`."""
        if self._used - self._merged > max(self._merged, MERGE_MIN_ROWS):
            self._merge()

    def _grow(self, rows: int) -> None:
        capacity = max(rows, 2 * self._store.shape[1], RESERVE_ROWS)
        store = huge_page_empty((len(self._store), capacity), np.int64)
        store[:, :self._used] = self._store[:, :self._used]
        self._store = store

    def _merge(self) -> None:
        self._check()
        if self._used == self._merged:
            return
        try:
            self._merge_in_place()
        except BaseException:
            self._broken = True
            raise

    def _merge_in_place(self) -> None:
        """Sort and reduce all rows, the result written over the store's first places; the work rows are the
        chunks' two largest work buffers ("residual", "idx"), free between chunks."""
        rows, work, store = self._used, self._work, self._store
        order, keys, starts = sorted_groups(store[0, :rows], work.get("residual", rows, np.int64))
        m = len(starts)
        store[0, :m] = keys
        ends = run_ends(starts, rows)
        gathered, at_ends = work.get("idx", rows, np.int64), work.get("residual", m, np.int64)
        n, e = self._n_sum, self._n_ext
        for j in range(1, 1 + n):   # one contiguous row at a time, written back once it has been read whole
            np.take(store[j, :rows], order, out=gathered, mode="clip")   # order is a permutation: in range
            run_sums(gathered, starts, out=store[j, :m], overwrite=True, ends=ends, work=at_ends)   # exact
        for j in range(1 + n, 1 + n + 2 * e):
            reduce = np.minimum if j < 1 + n + e else np.maximum
            values = np.take(store[j, :rows].view(np.float64), order, out=gathered.view(np.float64), mode="clip")
            store[j, :m] = reduce.reduceat(values, starts).view(np.int64)
        self._merged = self._used = m

    @property
    def keys(self) -> np.ndarray:
        """(m,) sorted unique keys (a view of the store, valid until the next add)."""
        self._merge()
        return self._store[0, :self._merged]

    @property
    def sums(self) -> np.ndarray:
        """(m, n_sum) int64 (a view of the store, valid until the next add)."""
        self._merge()
        return self._store[1:1 + self._n_sum, :self._merged].T

    @property
    def mins(self) -> np.ndarray:
        """(m, n_ext) float64 minima (a view of the store, valid until the next add)."""
        self._merge()
        return self._store[1 + self._n_sum:1 + self._n_sum + self._n_ext, :self._merged].view(np.float64).T

    @property
    def maxs(self) -> np.ndarray:
        """(m, n_ext) float64 maxima (a view of the store, valid until the next add)."""
        self._merge()
        return self._store[1 + self._n_sum + self._n_ext:, :self._merged].view(np.float64).T
