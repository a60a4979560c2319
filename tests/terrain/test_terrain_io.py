"""Grids condensed from chunked clouds, and the PLY / LAS / LAZ / GeoTIFF / PNG writers."""

import re

import numpy as np
import pytest
from pyproj import CRS, Transformer

from mri3d.errors import InputError
from mri3d.frames.geodesy import LocalFrame, crs_from_geodetic, geodetic_from_crs
from mri3d.terrain import column_store
from mri3d.terrain.grid import ElevationGrid, VoxelGrid, local_tmerc, write_geotiff
from mri3d.terrain.writers import PointCloudWriter, false_colour_by_height, plot_views, read_ply

FRAME = LocalFrame(49.0110, 8.4160, 115.0)  # Karlsruhe; inside UTM zone 32


def cloud(n=60_000, seed=1):
    """A rough field with a ditch, positions far from round numbers, colours random."""
    rng = np.random.default_rng(seed)
    e = rng.uniform(-73.3, 91.7, n)
    nn = rng.uniform(-40.1, 55.9, n)
    z = 0.3 * np.sin(e / 7.0) + 0.02 * nn - 1.5 * (np.abs(e - 10) < 2) + rng.normal(0, 0.05, n)
    rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    return np.column_stack([e, nn, z + 123.456789]), rgb


def chunks(n, seed):
    """Random chunk boundaries over a random permutation of 0..n-1."""
    rng = np.random.default_rng(seed)
    order = rng.permutation(n)
    cuts = np.sort(rng.choice(np.arange(1, n), 7, replace=False))
    return np.split(order, cuts)


# --- accumulation --------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_voxel_grid_chunked_equals_all_at_once_exactly(seed):
    p, c = cloud()
    whole = VoxelGrid(0.5, origin_enu=(-3.2, 7.1, 100.0))
    whole.add(p, c)
    parts = VoxelGrid(0.5, origin_enu=(-3.2, 7.1, 100.0))
    for idx in chunks(len(p), seed):
        parts.add(p[idx], c[idx])
    a, b = whole.points(), parts.points()
    for x, y in zip(a, b):
        assert x.dtype == y.dtype and np.array_equal(x, y)  # bit for bit
    # and the means are right: compare with a plain per-voxel computation
    pos, rgb, count = a
    assert count.sum() == len(p) and len(whole) == len(count)
    key = np.floor((p - whole.origin_enu) / 0.5).astype(int)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    ref = np.zeros((len(cnt), 3))
    np.add.at(ref, inv, p)
    ref /= cnt[:, None]
    ref_rgb = np.zeros((len(cnt), 3))
    np.add.at(ref_rgb, inv, c.astype(float))
    ref_rgb = np.floor(ref_rgb / cnt[:, None] + 0.5)
    order = np.lexsort(np.floor((pos - whole.origin_enu) / 0.5).T[::-1])
    ref_order = np.lexsort(np.unique(key, axis=0).T[::-1])
    assert np.array_equal(np.sort(count), np.sort(cnt))
    assert np.abs(pos[order] - ref[ref_order]).max() < 1e-6
    assert np.array_equal(rgb[order], ref_rgb[ref_order].astype(np.uint8))


@pytest.mark.parametrize("seed", [0, 3])
def test_elevation_grid_chunked_equals_all_at_once_and_bounds_grow(seed):
    p, _ = cloud()
    whole = ElevationGrid(2.0)
    whole.add(p)
    parts = ElevationGrid(2.0)
    # chunks sorted west -> east so the bounds really grow as they come
    by_east = np.argsort(p[:, 0])
    first = by_east[: len(p) // 4]
    parts.add(p[first])
    w0 = parts.rasters()["transform"]
    rest = by_east[len(p) // 4:]
    for idx in chunks(len(rest), seed):
        parts.add(p[rest[idx]])
    a, b = whole.rasters(), parts.rasters()
    assert a["transform"] == b["transform"]
    assert b["min"].shape[1] > 2 * (np.ptp(p[first, 0]) // 2.0)  # grew eastwards
    assert w0[0] == b["transform"][0]
    for k in ("min", "max", "mean", "count"):
        assert np.array_equal(a[k], b[k], equal_nan=True), k
    # independent check of one cell, rows north -> south
    west, north, cell = a["transform"]
    e, n = 10.3, 20.9
    r, col = int((north - n) // cell), int((e - west) // cell)
    inside = (np.floor(p[:, 0] / 2) == np.floor(e / 2)) & (np.floor(p[:, 1] / 2) == np.floor(n / 2))
    assert a["count"][r, col] == inside.sum() > 0
    assert a["min"][r, col] == p[inside, 2].min() and a["max"][r, col] == p[inside, 2].max()
    assert abs(a["mean"][r, col] - p[inside, 2].mean()) < 1e-6


def test_grids_merged_in_place_and_grown_equal_one_merge_at_the_end(monkeypatch):
    """Stores of 16 rows that double as rows come, merged in place every 50 held rows, give the same voxels and
    cells as one merge at the end; a refused add between them leaves both grids as they were."""
    from mri3d.terrain import grid

    p, c = cloud()
    at_end_voxels, at_end_cells = VoxelGrid(0.5), ElevationGrid(2.0)
    at_end_voxels.add(p, c)
    at_end_cells.add(p)
    monkeypatch.setattr(grid, "CHUNK_POINTS", 97)
    monkeypatch.setattr(column_store, "MERGE_MIN_ROWS", 50)
    monkeypatch.setattr(column_store, "RESERVE_ROWS", 16)
    voxels, cells = VoxelGrid(0.5), ElevationGrid(2.0)
    for idx in chunks(len(p), 5):
        voxels.add(p[idx], c[idx])
        cells.add(p[idx])
        before = voxels.points(), cells.rasters()
        far = np.vstack([p[:150], [[3e12, 0.0, 0.0]]])     # refused in its second chunk: the first's rows go
        with pytest.raises(InputError):
            voxels.add(far, np.zeros((151, 3), np.uint8))
        with pytest.raises(InputError):
            cells.add(far)
        after = voxels.points(), cells.rasters()
        for x, y in zip(before[0], after[0]):
            assert np.array_equal(x, y)
        for k in ("min", "max", "mean", "count"):
            assert np.array_equal(before[1][k], after[1][k], equal_nan=True), k
    for x, y in zip(at_end_voxels.points(), voxels.points()):
        assert x.dtype == y.dtype and np.array_equal(x, y)
    a, b = at_end_cells.rasters(), cells.rasters()
    for k in ("min", "max", "mean", "count"):
        assert np.array_equal(a[k], b[k], equal_nan=True), k


def test_grids_refuse_bad_input():
    with pytest.raises(InputError):
        VoxelGrid(0.0)
    with pytest.raises(InputError):
        VoxelGrid(1.0).add(np.zeros((3, 2)), np.zeros((3, 3), np.uint8))
    with pytest.raises(InputError):
        ElevationGrid(1.0).add(np.array([[0, 0, np.nan]]))
    with pytest.raises(InputError):
        ElevationGrid(1.0).rasters()


# --- point cloud files ---------------------------------------------------------------------------

def utm(p):
    g = FRAME.geodetic_from_enu(p)
    return crs_from_geodetic("EPSG:32632", g[:, 0], g[:, 1], g[:, 2])


@pytest.mark.parametrize("crs", [None, "EPSG:32632"])
def test_ply_round_trip(tmp_path, crs):
    p, c = cloud(5000)
    path = tmp_path / "c.ply"
    with PointCloudWriter(path, FRAME, crs) as w:
        for idx in np.array_split(np.arange(len(p)), 3):
            w.write(p[idx], c[idx])
    assert w.count == 5000
    lines, body = read_ply(path)
    assert lines[:2] == ["ply", "format binary_little_endian 1.0"]
    assert "element vertex 00000000000000005000" in lines
    assert any(line.startswith("comment frame enu origin lat_deg=49.011 lon_deg=8.416 h_m=115.0")
               for line in lines)
    crs_line = next(line for line in lines if line.startswith("comment crs "))
    expected = p if crs is None else utm(p)
    if crs is None:
        assert "local ENU" in crs_line
    else:
        assert crs_line == "comment crs EPSG:32632"
        wkt = next(line for line in lines if line.startswith("comment crs_wkt "))[len("comment crs_wkt "):]
        assert CRS.from_wkt(wkt) == CRS("EPSG:32632")
    assert np.array_equal(np.column_stack([body["x"], body["y"], body["z"]]), expected)
    assert np.array_equal(np.column_stack([body["red"], body["green"], body["blue"]]), c)
    assert path.stat().st_size == len(("\n".join(lines) + "\n").encode()) + 27 * 5000


@pytest.mark.parametrize("suffix", ["las", "laz"])
@pytest.mark.parametrize("crs", [None, "EPSG:32632"])
def test_las_laz_round_trip(tmp_path, suffix, crs):
    import laspy

    p, c = cloud(5000)
    path = tmp_path / f"c.{suffix}"
    with PointCloudWriter(path, FRAME, crs) as w:
        for idx in np.array_split(np.arange(len(p)), 4):
            w.write(p[idx], c[idx])
    assert w.close() == 5000
    las = laspy.read(path)
    assert str(las.header.version) == "1.4" and las.header.point_format.id == 7
    assert np.allclose(las.header.scales, 0.001)
    assert las.header.are_points_compressed == (suffix == "laz")
    expected = p if crs is None else utm(p)
    got = np.column_stack([las.x, las.y, las.z])
    assert np.abs(got - expected).max() <= 0.0005 + 1e-9  # half the 1 mm scale
    rgb16 = np.column_stack([las.red, las.green, las.blue])
    assert np.array_equal(rgb16 >> 8, c) and np.array_equal(rgb16, c.astype(np.uint16) * 257)
    want = CRS.from_proj4(local_tmerc(FRAME)) if crs is None else CRS(crs)
    assert las.header.parse_crs() == want


def test_failed_write_leaves_no_file(tmp_path):
    path = tmp_path / "bad.ply"
    with pytest.raises(InputError):
        with PointCloudWriter(path, FRAME) as w:
            w.write(np.zeros((2, 3)), np.zeros((2, 3), np.uint8))
            w.write(np.zeros((2, 3)), np.zeros((3, 3), np.uint8))
    assert not path.exists()
    with pytest.raises(InputError):
        PointCloudWriter(tmp_path / "x.xyz", FRAME)


# --- GeoTIFF -------------------------------------------------------------------------------------

def test_local_tmerc_equals_enu_within_a_millimetre_to_3_km():
    t = Transformer.from_crs("EPSG:4979", local_tmerc(FRAME), always_xy=True)
    ang = np.linspace(0, 2 * np.pi, 73)
    for d, limit in [(1000, 1e-4), (3000, 1e-3)]:
        enu = np.column_stack([d * np.cos(ang), d * np.sin(ang), np.zeros_like(ang)])
        g = FRAME.geodetic_from_enu(enu)
        x, y = t.transform(g[:, 1], g[:, 0])
        assert np.hypot(x - enu[:, 0], y - enu[:, 1]).max() < limit
    # with k = 1 it would not hold: the tangent plane sits 115 m above the ellipsoid
    t1 = Transformer.from_crs("EPSG:4979", re.sub(r"\+k=\S+", "+k=1", local_tmerc(FRAME)),
                              always_xy=True)
    x, _ = t1.transform(*FRAME.geodetic_from_enu([[3000.0, 0, 0]])[0, [1, 0]])
    assert abs(x - 3000.0) > 0.05


def grid_with_block():
    p, _ = cloud()
    g = ElevationGrid(1.0)
    g.add(p)
    # a 3 x 3 m block of 140 m heights at ENU east 30..33, north 5..8
    e, n = np.meshgrid(np.arange(30.25, 33, 0.5), np.arange(5.25, 8, 0.5))
    g.add(np.column_stack([e.ravel(), n.ravel(), np.full(e.size, 140.0)]))
    return g


def test_geotiff_local_round_trip(tmp_path):
    import rasterio

    g = grid_with_block()
    r = g.rasters()
    path = write_geotiff(tmp_path / "dem.tif", g, FRAME, statistic="max")
    with rasterio.open(path) as ds:
        band = ds.read(1)
        assert ds.dtypes[0] == "float32" and np.isnan(ds.nodata)
        assert ds.descriptions[0].startswith("max ENU up")
        west, north, cell = r["transform"]
        assert tuple(ds.transform)[:6] == (cell, 0.0, west, 0.0, -cell, north)
        assert CRS.from_wkt(ds.crs.to_wkt()) == CRS.from_proj4(local_tmerc(FRAME))
        assert np.array_equal(band, r["max"].astype(np.float32), equal_nan=True)
        row, col = ds.index(31.5, 6.5)  # ENU position in the block
        assert band[row, col] == 140.0
        row, col = ds.index(10.3, 20.9)
        assert band[row, col] == np.float32(r["max"][int(north - 20.9), int(10.3 - west)])
    with pytest.raises(InputError):
        write_geotiff(tmp_path / "x.tif", g, FRAME, statistic="median")


def test_geotiff_utm_resampled_by_cell_centres(tmp_path):
    import rasterio

    g = grid_with_block()
    r = g.rasters()
    path = write_geotiff(tmp_path / "dem_utm.tif", g, FRAME, crs="EPSG:32632", statistic="max")
    with rasterio.open(path) as ds:
        band = ds.read(1)
        assert CRS.from_wkt(ds.crs.to_wkt()) == CRS("EPSG:32632")
        assert ds.res == (1.0, 1.0) and ds.transform.c % 1.0 == 0 and ds.transform.f % 1.0 == 0
        # the block centre, ENU (31.5, 6.5, 140), lands where pyproj puts it in UTM
        x, y, h = utm(np.array([[31.5, 6.5, 140.0]]))[0]
        row, col = ds.index(x, y)
        assert abs(band[row, col] - h) < 1e-4  # 140 m ENU up -> ellipsoidal height
        assert abs(h - (115.0 + 140.0)) < 0.01
        # any output cell: its centre through pyproj into ENU names the source cell of its value
        west, north, cell = r["transform"]
        checked = 0
        for row, col in [(10, 20), (40, 60), (70, 120), (90, 30)]:
            cx, cy = ds.xy(row, col)
            lat, lon, _ = geodetic_from_crs("EPSG:32632", np.array([[cx, cy, FRAME.h_m]]))[0]
            e, n, _ = FRAME.enu_from_geodetic(lat, lon, FRAME.h_m)[0]
            src = r["max"][int((north - n) // cell), int((e - west) // cell)]
            if np.isfinite(src):
                gg = FRAME.geodetic_from_enu([[e, n, src]])[0]
                assert abs(band[row, col] - gg[2]) < 1e-4
                checked += 1
        assert checked >= 3
    with pytest.raises(InputError):
        write_geotiff(tmp_path / "geo.tif", g, FRAME, crs="EPSG:4326")


# --- colour and pictures -------------------------------------------------------------------------

def test_false_colour_is_monotonic_in_height():
    z = np.random.default_rng(0).uniform(-5, 30, 2000)
    rgb = false_colour_by_height(z).astype(float)
    order = np.argsort(z)
    lum = (0.2126 * rgb[:, 0] + 0.7152 * rgb[:, 1] + 0.0722 * rgb[:, 2])[order]
    # 8-bit rounding may dip by less than one unit of red or blue; beyond that, never darker
    assert np.diff(lum).min() > -0.75 and lum[-1] - lum[0] > 150
    binned = [lum[i:i + 100].mean() for i in range(0, 2000, 100)]
    assert np.all(np.diff(binned) > 0)
    assert np.all(np.diff(rgb[order, 1]) >= 0)  # viridis green rises all the way
    assert false_colour_by_height([1.0, 1.0]).shape == (2, 3)


def test_plot_views_writes_png(tmp_path):
    p, _ = cloud(250_000)
    out = plot_views(p, false_colour_by_height(p[:, 2]), tmp_path / "views.png", "synthetic field")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000


def test_voxel_grid_counting_and_sorting_paths_agree_bit_for_bit(monkeypatch):
    """A compact chunk is reduced by counting, a sparse one by sorting; small chunks and early merges (the
    module's limits made tiny) give the same voxels, sums and colours, equal to a plain np.unique reference
    on the micrometre positions."""
    from mri3d.terrain import grid

    rng = np.random.default_rng(8)
    compact = rng.uniform(0, 3, (4000, 3))
    sparse = rng.uniform(-20, 20, (300, 3))              # a few far points: a sparse bounding box
    p = np.vstack([compact, sparse, compact[:500] + 0.013])
    c = rng.integers(0, 256, (len(p), 3), dtype=np.uint8)
    results = []
    for dense, chunk, merge in ((10 ** 9, 10 ** 9, 10 ** 9), (0, 10 ** 9, 10 ** 9), (10 ** 9, 777, 100),
                                (0, 613, 50), (8, 1000, 1000)):
        monkeypatch.setattr(grid, "DENSE_CELLS_PER_POINT", dense)
        monkeypatch.setattr(grid, "CHUNK_POINTS", chunk)
        monkeypatch.setattr(column_store, "MERGE_MIN_ROWS", merge)
        g = VoxelGrid(0.25, origin_enu=(1.5, -2.0, 0.7))
        for part in np.array_split(np.arange(len(p)), 3):
            g.add(p[part], c[part])
        results.append(g.points())
    for other in results[1:]:
        for x, y in zip(results[0], other):
            assert x.dtype == y.dtype and np.array_equal(x, y)
    q = np.rint((p - (1.5, -2.0, 0.7)) * 1e6).astype(np.int64)
    keys, inverse, counts = np.unique(q // 250000, axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(keys), 3), np.int64)
    np.add.at(sums, inverse.ravel(), q)
    pos, rgb, count = results[0]
    assert np.array_equal(count, counts)                  # key order: lexicographic (e, n, up) both ways
    np.testing.assert_array_equal(pos, (1.5, -2.0, 0.7) + sums / counts[:, None] * 1e-6)


def test_voxel_sums_exact_however_many_points_one_voxel_holds():
    """The sums share float64 bincounts while they fit: the three colours below 512 points in a voxel (17 bits
    each), red and green below 2**18 (26 bits each), east and north residuals below 671 points of a 10 cm voxel
    (26 bits), the count with the up residuals below 42,950 points (the up sum in 32 bits). 300, 1000 and
    300,000 points in one voxel take each way; every way the mean colour is the integer mean rounded half up and
    the mean position the integer mean of the micrometre positions."""
    rng = np.random.default_rng(4)
    for n in (300, 1000, 300_000):
        p = rng.uniform(0.0, 0.099, (n, 3))
        c = rng.integers(0, 256, (n, 3), dtype=np.uint8)
        g = VoxelGrid(0.1)
        g.add(p, c)
        pos, rgb, count = g.points()
        sums = c.astype(np.int64).sum(axis=0)
        assert count.tolist() == [n]
        assert rgb[0].tolist() == ((2 * sums + n) // (2 * n)).tolist()
        q = np.rint(p * 1e6).astype(np.int64).sum(axis=0)
        np.testing.assert_array_equal(pos[0], q / n * 1e-6)


def test_voxel_grid_in_huge_page_memory_equals_a_plain_reference(monkeypatch):
    """Chunks of 400,000 points put the work arrays, the held sums and the merge's rows in their own huge-page
    mappings (4 MB and more): the voxels, counts, mean positions and colours must still equal a plain np.unique
    reference, with the merge reusing the chunks' work memory between adds."""
    from mri3d.terrain import grid

    monkeypatch.setattr(grid, "CHUNK_POINTS", 400_000)
    monkeypatch.setattr(column_store, "MERGE_MIN_ROWS", 300_000)
    rng = np.random.default_rng(12)
    p = rng.uniform((-30.0, -10.0, -2.0), (30.0, 10.0, 1.0), (1_000_000, 3))
    c = rng.integers(0, 256, (len(p), 3), dtype=np.uint8)
    g = VoxelGrid(0.2, origin_enu=(0.05, -0.3, 0.0))
    g.add(p[:900_000], c[:900_000])
    g.add(p[900_000:], c[900_000:])
    pos, rgb, count = g.points()
    q = np.rint((p - (0.05, -0.3, 0.0)) * 1e6).astype(np.int64)
    keys, inverse, counts = np.unique(q // 200_000, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    sums = np.zeros((len(keys), 3), np.int64)
    np.add.at(sums, inverse, q)
    colour = np.zeros((len(keys), 3), np.int64)
    np.add.at(colour, inverse, c.astype(np.int64))
    assert np.array_equal(count, counts)
    np.testing.assert_array_equal(pos, (0.05, -0.3, 0.0) + sums / counts[:, None] * 1e-6)
    assert np.array_equal(rgb, (2 * colour + counts[:, None]) // (2 * counts[:, None]))


def test_huge_page_arrays_are_aligned_writable_and_apart():
    from mri3d.terrain.column_store import huge_page_empty as _empty

    a, b = _empty((3, 700_000), np.float64), _empty(5_000_000, np.int32)
    assert a.shape == (3, 700_000) and a.dtype == np.float64 and a.flags.c_contiguous and a.flags.writeable
    a[...] = 1.5
    b[...] = 7
    assert np.all(a == 1.5) and np.all(b == 7)
    if hasattr(__import__("mmap"), "MADV_HUGEPAGE"):
        assert a.ctypes.data % (2 << 20) == 0            # starts on a huge page's edge
    small = _empty(10, np.int64)
    assert small.shape == (10,) and small.dtype == np.int64


def test_voxel_sums_exact_with_every_packed_field_at_its_fullest():
    """Points at a 10 cm voxel's far corner with colour 255: each packed sum as large as that many points can
    make it, on both sides of every sharing bound (512 and 2**18 points for the colours, 671 for east and north;
    the up sum 99,999 n passes 2**32 from 42,951 points, where the count must stop sharing its bincount)."""
    for n in (511, 512, 670, 671, 1000, 42_950, 42_951, 60_000, 300_000):
        p = np.full((n, 3), 0.099999)
        c = np.full((n, 3), 255, np.uint8)
        g = VoxelGrid(0.1)
        g.add(p, c)
        pos, rgb, count = g.points()
        assert count.tolist() == [n]
        assert rgb[0].tolist() == [255, 255, 255]
        np.testing.assert_array_equal(pos[0], np.full(3, 99999 * n) / n * 1e-6)


def test_a_merge_cut_short_leaves_a_grid_that_refuses_to_answer(monkeypatch):
    """An exception inside a merge (memory, an interrupt) has overwritten part of the store: every later use
    of the grid is refused with a clear error instead of answering with wrong sums."""
    from mri3d.errors import StorageError

    p = np.random.default_rng(0).uniform(0, 20, (5000, 3))
    cells = ElevationGrid(1.0)
    cells.add(p[:2500])
    assert len(cells) > 0                       # merged once
    cells.add(p[2500:])
    real, calls = column_store.run_sums, []

    def fails_once(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise MemoryError("simulated")
        return real(*args, **kwargs)

    monkeypatch.setattr(column_store, "run_sums", fails_once)
    with pytest.raises(MemoryError):
        cells.rasters()
    monkeypatch.setattr(column_store, "run_sums", real)
    for use in (cells.rasters, lambda: cells.add(p[:10]), lambda: len(cells)):
        with pytest.raises(StorageError, match="interrupted merge"):
            use()


def test_huge_page_advice_refused_by_the_kernel_still_gives_arrays(monkeypatch):
    """Python's mmap module may know MADV_HUGEPAGE on a kernel that refuses it (EINVAL): the arrays, and a
    voxel grid, still work."""
    import mmap

    class NoHugePages(mmap.mmap):
        def madvise(self, *args):
            raise OSError(22, "Invalid argument")

    monkeypatch.setattr(column_store.mmap, "mmap", NoHugePages)
    a = column_store.huge_page_empty((2, 1_000_000), np.float64)
    a[...] = 3.0
    assert a.shape == (2, 1_000_000) and np.all(a == 3.0)
    g = VoxelGrid(0.5)
    g.add(np.random.default_rng(1).uniform(0, 30, (600_000, 3)), np.zeros((600_000, 3), np.uint8))
    assert g.points()[2].sum() == 600_000


def test_mean_colour_rounds_every_half_up():
    """Voxel k holds k + 1 points whose colour sums land on every remainder of the division, the halves
    included (sum = j * (k + 1) + r): the mean colour must be the integer quotient floor((2 sum + n) / (2 n))."""
    rng = np.random.default_rng(9)
    points, colours = [], []
    for k in range(60):
        n = k + 1
        target = rng.integers(0, 255 * n + 1, 3)                    # any sum n uint8 colours can make
        c = np.zeros((n, 3), np.int64)
        for j in range(3):
            c[:, j] = target[j] // n
            c[: target[j] % n, j] += 1                              # n colours summing to target[j]
        points.append(np.full((n, 3), 0.05) + (0.1 * k, 0.0, 0.0))
        colours.append(c.astype(np.uint8))
    p, c = np.vstack(points), np.vstack(colours)
    g = VoxelGrid(0.1)
    g.add(p, c)
    _, rgb, count = g.points()
    assert count.tolist() == list(range(1, 61))
    sums = np.array([cc.astype(np.int64).sum(axis=0) for cc in colours])
    n = count[:, None]
    assert np.array_equal(rgb, (2 * sums + n) // (2 * n))
    assert np.any((2 * sums) % (2 * n) == n)                         # exact halves were among them


def test_voxel_grid_refuses_a_bad_point_in_a_late_chunk_and_keeps_what_it_had(monkeypatch):
    from mri3d.terrain import grid

    monkeypatch.setattr(grid, "CHUNK_POINTS", 100)
    g = VoxelGrid(0.5)
    g.add(np.zeros((5, 3)), np.zeros((5, 3), np.uint8))
    for bad in (np.nan, np.inf, 1e12):
        p = np.random.default_rng(0).uniform(0, 10, (450, 3))
        p[420, 1] = bad
        with pytest.raises(InputError):
            g.add(p, np.zeros((450, 3), np.uint8))
    _, _, count = g.points()
    assert count.tolist() == [5]


def test_run_sums_equal_reduceat_even_when_the_running_sum_wraps():
    """The voxel sums are differences of an int64 running sum: equal to np.add.reduceat for runs of any length,
    also where the running sum passes 2**63 (each run's own sum fits), since int64 arithmetic wraps."""
    from mri3d.terrain.column_store import run_sums as _run_sums

    rng = np.random.default_rng(3)
    lengths = rng.integers(1, 5, 20_000)
    starts = np.r_[0, np.cumsum(lengths)[:-1]]
    small = rng.integers(-10**6, 10**6, lengths.sum())
    large = rng.integers(2**60, 2**61, lengths.sum())      # runs of at most 4 fit; the running sum wraps often
    for values in (small, large):
        np.testing.assert_array_equal(_run_sums(values, starts), np.add.reduceat(values, starts))
    assert np.cumsum(large)[-1] != large.astype(object).sum()  # the running sum did wrap
