"""Streaming writers for coloured point clouds (PLY, LAS/LAZ 1.4), false colour and pictures.

A :class:`PointCloudWriter` takes chunks of ENU points (DESIGN.md frame
``enu``) with uint8 colours and writes them straight to disk, so a cloud of
ten million points never has to sit in memory.

Coordinates in the file:
- crs None, PLY: the ENU coordinates (east, north, up metres at the frame origin).
- crs None, LAS/LAZ: the same ENU coordinates, labelled with the local
  transverse Mercator of :func:`mri3d.terrain.grid.local_tmerc` (equal to ENU
  horizontally within 1 mm out to 3 km near the tangent plane); z stays ENU up.
- crs 'EPSG:...' (either format): every chunk goes ENU -> geodetic -> that CRS
  through pyproj; for a 2D CRS z is the WGS 84 ellipsoidal height.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mri3d.errors import InputError
from mri3d.frames.geodesy import LocalFrame, crs_from_geodetic, parse_crs
from mri3d.terrain.grid import _as_points, _as_rgb, local_tmerc

PLY_DTYPE = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"),
                      ("red", "u1"), ("green", "u1"), ("blue", "u1")])
_COUNT_WIDTH = 20  # fixed-width vertex count, rewritten in place at close()
LAS_SCALE_M = 0.001


class PointCloudWriter:
    """Context manager streaming (points_enu, rgb) chunks to .ply, .las or .laz.

    PLY: binary little endian; x, y, z float64, red, green, blue uchar;
    comments give the frame origin and the CRS (a single-line WKT as well).
    LAS/LAZ: version 1.4, point format 7, RGB scaled to 16 bits (v * 257, so
    255 -> 65535 and v = R16 >> 8 reads it back), scales 1 mm, offsets at
    the frame origin's position in the file's CRS (rounded to 1 km), the CRS
    as WKT in a VLR (laspy ``add_crs``). If the ``with`` block raises, the
    incomplete file is deleted.
    """

    def __init__(self, path, frame: LocalFrame, crs: str | None = None):
        self.path = Path(path)
        self.frame = frame
        self.crs = crs
        self.count = 0
        self._closed = False
        suffix = self.path.suffix.lower()
        if suffix not in (".ply", ".las", ".laz"):
            raise InputError("must end in .ply, .las or .laz", "path")
        self.kind = suffix[1:]
        self._crs_obj = parse_crs(crs) if crs is not None else None
        if self.kind == "ply":
            self._open_ply()
        else:
            self._open_las()

    # --- coordinates ---------------------------------------------------------------
    def _file_coordinates(self, p: np.ndarray) -> np.ndarray:
        if self.crs is None:
            return p
        g = self.frame.geodetic_from_enu(p)
        return crs_from_geodetic(self.crs, g[:, 0], g[:, 1], g[:, 2])

    def _crs_description(self) -> tuple[str, str]:
        f = self.frame
        if self.crs is None:
            if self.kind == "ply":
                return ("local ENU (east, north, up metres; PROJ topocentric, WGS 84)", "")
            return ("local tmerc", local_tmerc(f))
        wkt = self._crs_obj.to_wkt()
        if not wkt.isascii():  # PLY headers are ASCII; WKT1 carries no free-text remarks
            wkt = self._crs_obj.to_wkt("WKT1_GDAL")
        if not wkt.isascii():
            wkt = wkt.encode("ascii", "replace").decode("ascii")
        return (self.crs, wkt)

    # --- PLY -----------------------------------------------------------------------
    def _open_ply(self) -> None:
        f = self.frame
        name, wkt = self._crs_description()
        lines = ["ply", "format binary_little_endian 1.0",
                 "comment generator mri3d.terrain.writers",
                 f"comment frame enu origin lat_deg={f.lat_deg!r} lon_deg={f.lon_deg!r} "
                 f"h_m={f.h_m!r} (WGS 84 ellipsoidal)",
                 f"comment crs {name}"]
        if wkt:
            lines.append(f"comment crs_wkt {wkt}")
        lines.append("element vertex " + "0" * _COUNT_WIDTH)
        lines += [f"property {t} {n}" for n, t in
                  (("x", "double"), ("y", "double"), ("z", "double"),
                   ("red", "uchar"), ("green", "uchar"), ("blue", "uchar"))]
        lines.append("end_header")
        header = ("\n".join(lines) + "\n").encode("ascii")
        self._count_at = header.index(b"element vertex ") + len(b"element vertex ")
        self._fh = open(self.path, "wb")
        self._fh.write(header)

    def _write_ply(self, xyz, rgb) -> None:
        body = np.empty(len(xyz), dtype=PLY_DTYPE)
        body["x"], body["y"], body["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        body["red"], body["green"], body["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
        self._fh.write(body.tobytes())

    def _close_ply(self) -> None:
        self._fh.seek(self._count_at)
        self._fh.write(f"{self.count:0{_COUNT_WIDTH}d}".encode("ascii"))
        self._fh.close()

    # --- LAS / LAZ -----------------------------------------------------------------
    def _open_las(self) -> None:
        import laspy
        from pyproj import CRS

        crs_obj = self._crs_obj if self._crs_obj is not None else CRS.from_proj4(local_tmerc(self.frame))
        header = laspy.LasHeader(point_format=7, version="1.4")
        header.scales = np.full(3, LAS_SCALE_M)
        origin = self._file_coordinates(np.zeros((1, 3)))[0]
        header.offsets = np.round(origin / 1000.0) * 1000.0
        header.add_crs(crs_obj)
        header.generating_software = "mri3d.terrain.writers"
        self._las_crs = crs_obj
        self._header = header
        self._writer = laspy.open(self.path, mode="w", header=header, do_compress=self.kind == "laz")

    def _write_las(self, xyz, rgb) -> None:
        import laspy

        q = np.rint((xyz - self._header.offsets) / LAS_SCALE_M)
        if np.abs(q).max(initial=0) >= 2**31 - 1:
            raise InputError("points lie too far from the offset for 1 mm LAS integers", "points_enu")
        rec = laspy.ScaleAwarePointRecord.zeros(len(xyz), header=self._header)
        rec.X, rec.Y, rec.Z = q[:, 0].astype(np.int32), q[:, 1].astype(np.int32), q[:, 2].astype(np.int32)
        c16 = rgb.astype(np.uint16) * 257
        rec.red, rec.green, rec.blue = c16[:, 0], c16[:, 1], c16[:, 2]
        self._writer.write_points(rec)

    # --- public --------------------------------------------------------------------
    def write(self, points_enu, rgb) -> None:
        """Append one chunk: (N, 3) ENU metres and (N, 3) uint8 colours."""
        if self._closed:
            raise InputError("the writer is closed", "writer")
        p = _as_points(points_enu)
        c = _as_rgb(rgb, len(p))
        if not len(p):
            return
        xyz = self._file_coordinates(p)
        if self.kind == "ply":
            self._write_ply(xyz, c)
        else:
            self._write_las(xyz, c)
        self.count += len(p)

    def close(self) -> int:
        """Finish the file (PLY: the vertex count goes into the header); returns the number of points."""
        if not self._closed:
            self._closed = True
            if self.kind == "ply":
                self._close_ply()
            else:
                self._writer.close()
        return self.count

    def __enter__(self) -> "PointCloudWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self.close()
        finally:
            if exc_type is not None and self.path.exists():
                os.unlink(self.path)


def read_ply(path) -> tuple[list[str], np.ndarray]:
    """(header lines, structured array) of a PLY written by :class:`PointCloudWriter`."""
    raw = Path(path).read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    lines = raw[:end].decode("ascii").splitlines()
    n = next(int(line.split()[2]) for line in lines if line.startswith("element vertex"))
    return lines, np.frombuffer(raw, dtype=PLY_DTYPE, count=n, offset=end)


def false_colour_by_height(z, cmap: str = "viridis", z_range: tuple[float, float] | None = None) -> np.ndarray:
    """(N, 3) uint8 colours of ``z`` through a matplotlib colour map, scaled min -> max of z
    (or over ``z_range``, so that chunks of one map share one scale).

    With viridis (the default) lightness rises monotonically with height.
    NaN heights are grey; equal heights all get the map's middle colour.
    """
    import matplotlib

    z = np.asarray(z, dtype=float).ravel()
    ok = np.isfinite(z)
    out = np.full((len(z), 3), 128, dtype=np.uint8)
    if not ok.any():
        return out
    lo, hi = (z[ok].min(), z[ok].max()) if z_range is None else z_range
    t = np.full(ok.sum(), 0.5) if hi == lo else np.clip((z[ok] - lo) / (hi - lo), 0.0, 1.0)
    rgba = matplotlib.colormaps[cmap](t)
    out[ok] = np.rint(rgba[:, :3] * 255).astype(np.uint8)
    return out


def plot_views(points_enu, rgb, out_png, title: str, max_points: int = 200_000) -> Path:
    """A PNG with the cloud from above (east, north) and from the side (along-track, up).

    Along-track is the principal horizontal direction of the points (their
    longest extent); at most ``max_points`` points (a fixed-seed random subset)
    are drawn. Axes in metres, equal scale.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = _as_points(points_enu)
    c = _as_rgb(rgb, len(p))
    if not len(p):
        raise InputError("no points to plot", "points_enu")
    if len(p) > max_points:
        keep = np.sort(np.random.default_rng(0).choice(len(p), max_points, replace=False))
        p, c = p[keep], c[keep]
    h = p[:, :2] - p[:, :2].mean(axis=0)
    w, V = np.linalg.eigh(h.T @ h)
    axis = V[:, 1] if V[0, 1] >= 0 else -V[:, 1]  # pointing east-ish
    along = h @ axis
    fig, (top, side) = plt.subplots(2, 1, figsize=(9, 9), dpi=110,
                                    gridspec_kw={"height_ratios": [2, 1]})
    s = max(0.2, min(4.0, 2e4 / len(p)))
    top.scatter(p[:, 0], p[:, 1], c=c / 255.0, s=s, linewidths=0)
    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel("east (m)")
    top.set_ylabel("north (m)")
    top.set_title(f"{title}: from above ({len(p)} points shown)")
    side.scatter(along, p[:, 2], c=c / 255.0, s=s, linewidths=0)
    side.set_aspect("equal", adjustable="datalim")
    bearing = np.degrees(np.arctan2(axis[0], axis[1])) % 360
    side.set_xlabel(f"along-track (m, bearing {bearing:.0f} deg from north)")
    side.set_ylabel("up (m)")
    side.set_title("from the side")
    fig.tight_layout()
    out = Path(out_png)
    fig.savefig(out)
    plt.close(fig)
    return out
