"""Global 3D terrain maps from stored pairs (Rovira-Mas): dense stereo -> ground gating -> ENU -> clouds and grids.

For each selected pair: rectify, dense SGBM disparity with a left-right check,
3D points in the rectified left camera frame with their colours, into the
left camera frame, into the vehicle-fixed ``ground`` frame (origin on the
ground below the camera, x forward, y left, z up) where the validity box
drops impossible points, and into the project's ENU frame with the stored
pose. Points stream to the writers chunk by chunk (one pair at a time), so
the map never needs all points in memory.

Pairs are selected along the drive (section 5): a pair with no reliable pose
never entered the database (ingest gates); of several pairs sharing one GNSS
fix only the first is used; a pair closer than ``min_spacing_m`` to the last
one used is skipped (overlapping images give double trunks). The report says
what was skipped and why.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mri3d.catalog import MAX_ID, project_frame
from mri3d.db.store import Store
from mri3d.errors import InputError, NotFoundError, StorageError
from mri3d.measure.rays import load_camera, pair_rectification
from mri3d.vision.rectification import PairRectification


@dataclass(frozen=True)
class ValidityBox:
    """Bounds in the ground frame (metres): x forward, y left, z up from the ground below the camera."""

    x_min_m: float = 0.5
    x_max_m: float = 20.0
    y_min_m: float = -10.0
    y_max_m: float = 10.0
    z_min_m: float = -0.5
    z_max_m: float = 5.0

    def __post_init__(self):
        v = np.array(list(asdict(self).values()), float)
        if not np.all(np.isfinite(v)) or not (self.x_min_m < self.x_max_m and self.y_min_m < self.y_max_m
                                                and self.z_min_m < self.z_max_m):
            raise InputError("must be finite with each minimum below its maximum", "box")

    def inside(self, p_ground: np.ndarray) -> np.ndarray:
        x, y, z = p_ground.T
        return ((x >= self.x_min_m) & (x <= self.x_max_m) & (y >= self.y_min_m) & (y <= self.y_max_m)
                & (z >= self.z_min_m) & (z <= self.z_max_m))


@dataclass(frozen=True)
class TerrainOptions:
    camera_height_m: float = 1.5
    box: ValidityBox = field(default_factory=ValidityBox)
    min_spacing_m: float = 1.0
    stride_px: int = 2
    num_disparities: int = 128
    crs: str | None = None
    false_colour: bool = False  # colour the points by height (viridis) instead of the image

    def __post_init__(self):
        if not (np.isfinite(self.camera_height_m) and self.camera_height_m > 0):
            raise InputError("must be a positive height in metres", "camera_height_m")
        if not (np.isfinite(self.min_spacing_m) and self.min_spacing_m >= 0):
            raise InputError("must be a distance >= 0 in metres", "min_spacing_m")
        if not (isinstance(self.stride_px, int) and 1 <= self.stride_px <= 16):
            raise InputError("must be an integer in [1, 16]", "stride_px")


def T_ground_from_cam(T_enu_from_cam: np.ndarray, camera_height_m: float) -> np.ndarray:
    """(4, 4) the vehicle-fixed ground frame from a camera pose: origin ``camera_height_m`` below the
    camera, x along the optical axis's horizontal direction, z up (ENU up), y left."""
    R = T_enu_from_cam[:3, :3]
    forward = np.array([R[0, 2], R[1, 2], 0.0])
    if np.linalg.norm(forward) < 1e-6:  # a camera looking straight down: forward is the image's up
        forward = np.array([-R[0, 1], -R[1, 1], 0.0])
    x = forward / np.linalg.norm(forward)
    z = np.array([0.0, 0.0, 1.0])
    y = np.cross(z, x)
    R_enu_from_ground = np.column_stack([x, y, z])
    origin = T_enu_from_cam[:3, 3] - camera_height_m * z
    T_enu_from_ground = np.eye(4)
    T_enu_from_ground[:3, :3], T_enu_from_ground[:3, 3] = R_enu_from_ground, origin
    return np.linalg.inv(T_enu_from_ground) @ T_enu_from_cam


def select_pairs(store: Store, drive_id: int, min_spacing_m: float) -> tuple[list[dict], list[dict]]:
    """(pairs to use, pairs skipped with a reason) in time order (see module docstring)."""
    items = store.pair_ids(drive_id)
    samples = store.sample_times(drive_id)
    used, skipped, last_fix, last_pos = [], [], None, None
    for item in sorted(items, key=lambda i: i["t_s"]):
        pair = store.get_pair(item["id"])
        left = load_camera(store, pair["left_image_id"])
        position = left.T_enu_from_cam[:3, 3]
        fix = int(np.searchsorted(samples, item["t_s"], side="right")) if len(samples) else None
        if fix is not None and fix == last_fix:
            skipped.append({"pair_id": item["id"], "reason_code": "same_gnss_fix",
                            "reason": f"shares GNSS fix {fix} with the previous pair used"})
            continue
        if last_pos is not None and np.linalg.norm(position - last_pos) < min_spacing_m:
            skipped.append({"pair_id": item["id"], "reason_code": "min_spacing",
                            "reason": f"{np.linalg.norm(position - last_pos):.2f} m from the last pair used "
                                      f"(< {min_spacing_m} m)"})
            continue
        used.append({"pair_id": item["id"], "left_image_id": pair["left_image_id"],
                     "right_image_id": pair["right_image_id"]})
        last_fix, last_pos = fix, position
    return used, skipped


def pair_points(store: Store, pair: dict, options: TerrainOptions) -> tuple[np.ndarray, np.ndarray, dict]:
    """(N, 3) ENU points and (N, 3) RGB of one pair inside the validity box, and its counts."""
    import cv2

    from mri3d.vision.dense_stereo import dense_disparity, points_from_disparity

    left, right = load_camera(store, pair["left_image_id"]), load_camera(store, pair["right_image_id"])
    rect: PairRectification = pair_rectification(left, right)
    colour = cv2.imread(left.path, cv2.IMREAD_COLOR)                # decoded once: grey from the colour
    gray_r = cv2.imread(right.path, cv2.IMREAD_GRAYSCALE)
    if colour is None or gray_r is None:
        raise StorageError(f"the image files of pair {pair['pair_id']} cannot be read")
    gray_l = cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)
    L, R = rect.rectify_image("left", gray_l), rect.rectify_image("right", gray_r)
    C = rect.rectify_image("left", colour)
    cx_offset = float(rect.K_right[0, 2] - rect.K_left[0, 2]) if rect.identity else 0.0
    dense = dense_disparity(L, R, num_disparities=options.num_disparities, cx_offset_px=cx_offset)
    p_rect, rgb, _ = points_from_disparity(dense.disparity_px, rect.K_rect, rect.baseline_m, C,
                                           cx_offset_px=cx_offset, stride=options.stride_px)
    p_cam = p_rect @ rect.R_rect_from_left  # x_cam = R_rect_from_left^T x_rect, for row vectors
    T_g = T_ground_from_cam(left.T_enu_from_cam, options.camera_height_m)
    p_ground = p_cam @ T_g[:3, :3].T + T_g[:3, 3]
    keep = options.box.inside(p_ground)
    T = left.T_enu_from_cam
    p_enu = p_cam[keep] @ T[:3, :3].T + T[:3, 3]
    return p_enu, rgb[keep], {"pair_id": pair["pair_id"], "points": int(keep.sum()),
                              "dropped_by_box": int((~keep).sum()), **dense.stats}


def build_terrain(store: Store, drive: str, out_path: str | Path, options: TerrainOptions | None = None,
                  voxel_m: float | None = None, grid_cell_m: float | None = None, grid_path: str | Path | None = None,
                  picture_path: str | Path | None = None, progress: bool = False) -> dict:
    """Build the map of a stored drive; returns the report (pairs used and skipped, points, files)."""
    from mri3d.terrain.grid import ElevationGrid, VoxelGrid, write_geotiff
    from mri3d.terrain.writers import PointCloudWriter, false_colour_by_height, plot_views

    options = options or TerrainOptions()
    row = store.find_drive(str(drive))
    if row is None:
        raise NotFoundError(f"no drive {drive!r}", "drive")
    frame = project_frame(store, row["project_id"])
    used, skipped = select_pairs(store, row["id"], options.min_spacing_m)
    if not used:
        raise InputError("the drive has no pair to map", "drive")
    started = time.perf_counter()
    heights = [load_camera(store, p["left_image_id"]).T_enu_from_cam[2, 3] for p in used]
    frame_up_range = (min(heights) - options.camera_height_m + options.box.z_min_m,
                      max(heights) - options.camera_height_m + options.box.z_max_m)
    voxels = VoxelGrid(voxel_m) if voxel_m else None
    grid = ElevationGrid(grid_cell_m) if grid_cell_m else None
    preview_p, preview_c, per_pair = [], [], []
    # the cloud is written beside its final name and renamed over it when whole: a reader (or a map being
    # rebuilt in follow mode) sees the previous complete map or the new one, never a half-written file
    out_path = Path(out_path)
    partial = out_path.with_name(f".{out_path.stem}.partial-{os.getpid()}-{threading.get_ident()}{out_path.suffix}")
    writer = PointCloudWriter(partial, frame, options.crs)
    complete = False
    try:
        for pair in tqdm(used, desc=f"terrain {row['name']}", unit="pair", disable=not progress):
            p, c, counts = pair_points(store, pair, options)
            if options.false_colour and len(p):
                c = false_colour_by_height(p[:, 2], z_range=frame_up_range)
            per_pair.append(counts)
            if voxels is not None:
                voxels.add(p, c)
            else:
                writer.write(p, c)
            if grid is not None:
                grid.add(p)
            if picture_path and len(p):
                pick = np.random.default_rng(pair["pair_id"]).choice(len(p), min(len(p), 20000), replace=False)
                preview_p.append(p[pick])
                preview_c.append(c[pick])
        if voxels is not None:
            vp, vc, _ = voxels.points()
            writer.write(vp, vc)
        written = writer.close()
        os.replace(partial, out_path)
        complete = True
    finally:
        if not complete:  # an error or an interrupt: the previous map (if any) stays as it was
            with contextlib.suppress(Exception):
                writer.close()
            partial.unlink(missing_ok=True)
    files = {"cloud": str(out_path.resolve())}   # absolute: a server started elsewhere must find them
    if grid is not None and grid_path:
        files["grid"] = str(Path(write_geotiff(grid_path, grid, frame, options.crs)).resolve())
    if picture_path and preview_p:
        files["picture"] = str(Path(plot_views(np.vstack(preview_p), np.vstack(preview_c), picture_path,
                                               f"{row['name']}: {written} points")).resolve())
    return {"drive": row["name"], "pairs_used": len(used), "pairs_skipped": skipped, "points_written": written,
            "points_dropped_by_box": int(sum(c["dropped_by_box"] for c in per_pair)), "per_pair": per_pair,
            "options": {**asdict(options), "voxel_m": voxel_m, "grid_cell_m": grid_cell_m},
            "seconds": time.perf_counter() - started, "files": files}


def record_map(store: Store, report: dict) -> int:
    """Keep a built map on record (path, format, CRS, counts, report); returns its id."""
    row = store.find_drive(report["drive"])
    report = {**report, "files": {k: str(Path(v).resolve()) for k, v in report["files"].items()}}
    path = Path(report["files"]["cloud"])
    with store.write() as tx:
        return tx.insert_terrain_map(row["id"], str(path), path.suffix.lstrip(".").lower(),
                                     report["options"].get("crs"), report["points_written"],
                                     report["pairs_used"], report)


def maps_json(store: Store, map_id: int | None = None) -> list[dict]:
    """Recorded terrain maps with their status, files (absolute paths on this machine, and whether they still
    exist) and counts. The HTTP API shows the files without their paths (``public_map_json``)."""
    if map_id is not None and not 0 < map_id <= MAX_ID:
        raise NotFoundError(f"no terrain map with id {map_id}", "map_id")
    out = []
    for m in store.terrain_maps(map_id):
        files = (m["report"] or {}).get("files", {})
        out.append({"id": m["id"], "drive": m["drive_name"], "status": m["status"], "created_at": m["created_at"],
                    "format": m["format"], "crs": m["crs"] or "enu (project frame)", "points": m["points"],
                    "pairs_used": m["pairs_used"],
                    "files": {k: {"path": v, "exists": Path(v).is_file()} for k, v in files.items()},
                    "pairs_skipped": (m["report"] or {}).get("pairs_skipped", [])})
    if map_id is not None and not out:
        raise NotFoundError(f"no terrain map with id {map_id}", "map_id")
    return out


def map_file(store: Store, map_id: int, kind: str) -> Path:
    """The path of one file of a recorded map; NotFoundError for an unknown map or kind, StorageError when the
    file has gone (or was recorded with a path relative to a directory this process does not know)."""
    files = maps_json(store, map_id)[0]["files"]
    if kind not in files:
        raise NotFoundError(f"map {map_id} has no {kind!r} file (it has {sorted(files)})", "kind")
    path = Path(files[kind]["path"])
    if not (path.is_absolute() and path.is_file()):
        raise StorageError(f"the {kind} file of map {map_id} ({path}) is gone from disk")
    return path


def public_map_json(m: dict) -> dict:
    """A map as ``maps_json`` gives it, its files named by kind, file name and size instead of server paths."""
    files = {}
    for kind, f in m["files"].items():
        path = Path(f["path"])
        exists = path.is_absolute() and path.is_file()
        files[kind] = {"name": path.name, "exists": exists, "size_bytes": path.stat().st_size if exists else None}
    return {**m, "files": files}
