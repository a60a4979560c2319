"""Command line: terrain maps and rig design."""

from __future__ import annotations

from pathlib import Path

import click

from mri3d.cli.common import db_option, echo_json, main, open_store, parse_floats, reports_errors
from mri3d.errors import InputError, Mri3dError


@main.group()
def terrain():
    """Global 3D terrain maps from the stored pairs (Rovira-Mas)."""


def only_drive(store) -> str:
    """The name of the database's only drive; InputError asking for --drive otherwise."""
    drives = store.drive_names()
    if len(drives) != 1:
        raise InputError(f"name one of the {len(drives)} drives with --drive", "drive")
    return drives[0]


def _box(text: str | None):
    from mri3d.terrain.maps import ValidityBox

    if text is None:
        return ValidityBox()
    return ValidityBox(*parse_floats(text, 6, "box"))


@terrain.command("build")
@db_option
@click.option("--out", "out_file", required=True, type=click.Path(dir_okay=False), help=".ply, .las or .laz")
@click.option("--drive", help="Drive name or id (default: the only drive).")
@click.option("--crs", help="Write coordinates in this CRS (default: the project's ENU frame).")
@click.option("--voxel", "voxel_m", type=float, help="Condense into voxels of this size (m): mean position and colour.")
@click.option("--box", help="Validity box in ground coordinates: XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX (m; x forward, "
                            "y left, z up from the ground below the camera).")
@click.option("--camera-height-m", type=float, default=1.5, show_default=True, help="Camera height above ground.")
@click.option("--min-spacing-m", type=float, default=1.0, show_default=True, help="Distance travelled between pairs.")
@click.option("--stride", "stride_px", type=int, default=2, show_default=True, help="Use every n-th pixel.")
@click.option("--grid", "grid_path", type=click.Path(dir_okay=False), help="Also write an elevation GeoTIFF.")
@click.option("--cell", "cell_m", type=float, default=0.25, show_default=True, help="Grid cell size (m).")
@click.option("--picture", "picture_path", type=click.Path(dir_okay=False), help="A PNG of the map from above and side.")
@click.option("--false-colour", is_flag=True, help="Colour the points by height instead of by the image.")
@click.option("--follow", is_flag=True, help="Then keep adding pairs as they are ingested (Ctrl-C to stop).")
@click.option("--follow-idle-s", type=float, default=None, help="With --follow: stop after this long without news.")
@click.option("--json", "as_json", is_flag=True)
@reports_errors
def terrain_build(db_path, out_file, drive, crs, voxel_m, box, camera_height_m, min_spacing_m, stride_px, grid_path,
                  cell_m, picture_path, false_colour, follow, follow_idle_s, as_json):
    """Dense stereo of every selected pair into one coloured point cloud (and grids).

    With ``--follow`` the map is rebuilt whenever the drive's pair count changes (a drive not there yet is
    waited for), each rebuild replacing the files whole; Ctrl-C (SIGINT) or SIGTERM stops it cleanly: the
    last complete map stays, its report is printed and the exit status is 0.
    """
    import signal
    import threading

    from mri3d.terrain.maps import TerrainOptions, build_terrain, record_map

    options = TerrainOptions(camera_height_m=camera_height_m, box=_box(box), min_spacing_m=min_spacing_m,
                             stride_px=stride_px, crs=crs, false_colour=false_colour)
    report = None
    with open_store(db_path) as store:
        drive = drive or only_drive(store)
        if not follow:
            report = build_terrain(store, drive, out_file, options, voxel_m, cell_m if grid_path else None,
                                   grid_path, picture_path, progress=not as_json)
            report["map_id"] = record_map(store, report)
        else:
            main_thread = threading.current_thread() is threading.main_thread()  # signals reach only that one
            previous = {sig: signal.signal(sig, _stop_following) for sig in (signal.SIGINT, signal.SIGTERM)} \
                if main_thread else {}
            try:
                report = _follow(store, drive, out_file, options, voxel_m, cell_m if grid_path else None, grid_path,
                                 picture_path, follow_idle_s, as_json)
            finally:
                for sig, handler in previous.items():
                    signal.signal(sig, handler)
    if report is None:
        raise Mri3dError(f"stopped before drive {drive} had a pair to map")
    if as_json:
        echo_json({k: v for k, v in report.items() if k != "per_pair"})
        return
    click.echo(f"map {report['map_id']} of {report['drive']}: {report['pairs_used']} pairs, "
               f"{report['points_written']} points ({report['points_dropped_by_box']} outside the validity box), "
               f"{report['seconds']:.1f} s")
    for item in report["pairs_skipped"]:
        click.echo(f"  skipped pair {item['pair_id']}: {item['reason']}")
    for kind, path in report["files"].items():
        click.echo(f"  {kind}: {path}")


class _StopFollowing(Exception):
    """Raised by the SIGINT/SIGTERM handler of ``terrain build --follow``."""


def _stop_following(signum, frame):
    raise _StopFollowing(signum)


def _follow(store, drive, out_file, options, voxel_m, cell_m, grid_path, picture_path, follow_idle_s, as_json):
    """Rebuild the map whenever the drive's pairs change, until stopped or idle; the last complete report."""
    import time

    from mri3d.terrain.maps import build_terrain, record_map

    report, seen, idle_since, waiting_said = None, None, time.monotonic(), False
    try:
        while True:
            row = store.find_drive(drive)
            count = store.pair_count(row["id"]) if row else 0
            if count and count != seen:
                report = build_terrain(store, drive, out_file, options, voxel_m, cell_m, grid_path, picture_path,
                                       progress=not as_json)
                report["map_id"] = record_map(store, report)
                seen, idle_since = count, time.monotonic()
                click.echo(f"map {report['map_id']}: {report['pairs_used']} pairs, {report['points_written']} "
                           f"points", err=True)
            elif not count and not waiting_said:
                click.echo(f"waiting for pairs of drive {drive}", err=True)
                waiting_said = True
            if follow_idle_s is not None and time.monotonic() - idle_since > follow_idle_s:
                break
            time.sleep(1.0)
    except _StopFollowing:
        click.echo("stopped following" + (f"; the map is map {report['map_id']}" if report else ""), err=True)
    return report


@main.command("calibrate")
@click.option("--pattern", default="9x6", show_default=True, help="Inner corners of the chessboard, COLUMNSxROWS.")
@click.option("--square-m", type=float, required=True, help="Side of one square, metres.")
@click.option("--left", "left_glob", required=True, help="Glob of the left images, e.g. 'DIR/left*.jpg' (quoted).")
@click.option("--right", "right_glob", required=True, help="Glob of the right images (paired in sorted order).")
@click.option("--out", "out_file", type=click.Path(dir_okay=False), help="Write the report (with the rig) here.")
@click.option("--name", default="stereo-rig", show_default=True, help="The rig's name in the manifest.")
@click.option("--no-jackknife", is_flag=True, help="Skip the jackknife sigmas of the stereo extrinsics.")
@click.option("--json", "as_json", is_flag=True)
@reports_errors
def calibrate_command(pattern, square_m, left_glob, right_glob, out_file, name, no_jackknife, as_json):
    """Calibrate a stereo rig from chessboard image pairs: both cameras' K and distortion, the stereo extrinsics
    (T_left_from_right), RMS and per-view errors, sigmas, and the views dropped and why."""
    import json as json_module

    from mri3d.vision.calibration import Pattern, calibrate

    report = calibrate(left_glob, right_glob, Pattern.parse(pattern, square_m), jackknife=not no_jackknife, name=name)
    if out_file:
        Path(out_file).write_text(json_module.dumps(report, indent=1) + "\n")
    if as_json:
        echo_json(report)
        return
    for side in ("left", "right"):
        K, s = report["rig"]["cameras"][side]["K"], report["sigmas"][side]
        click.echo(f"{side:5s}: fx {K[0][0]:.2f} +- {s['fx_px']:.2f}  fy {K[1][1]:.2f} +- {s['fy_px']:.2f}  "
                   f"cx {K[0][2]:.2f} +- {s['cx_px']:.2f}  cy {K[1][2]:.2f} +- {s['cy_px']:.2f} px   RMS "
                   f"{report['rms_px'][side]:.3f} px")
    ext = report["sigmas"].get("extrinsics", {})
    click.echo(f"baseline {report['baseline_m']:.5f} m" + (f" +- {ext['baseline_m']:.5f} ({ext['method']})"
                                                             if ext else "") + f", stereo RMS "
               f"{report['rms_px']['stereo']:.3f} px; rectified y-parallax median "
               f"{report['rectified_y_parallax_px']['median_abs']:.3f} px, p95 "
               f"{report['rectified_y_parallax_px']['p95_abs']:.3f} px")
    click.echo(f"views: {report['views_used']} used, {report['views_dropped']} dropped")
    for v in report["views"]:
        if not v["used"]:
            click.echo(f"  dropped {v['left']} / {v['right']}: {v['reason']}")
    if out_file:
        click.echo(f"wrote {out_file} (its rig section goes into a manifest; {report['note']})")


@main.command("rig-design")
@click.option("--baseline-m", type=float, required=True, help="Stereo baseline (m).")
@click.option("--focal-mm", type=float, required=True, help="Lens focal length (mm).")
@click.option("--pixel-um", type=float, required=True, help="Pixel pitch (micrometres).")
@click.option("--width-px", type=int, required=True, help="Image width (pixels).")
@click.option("--height-px", type=int, required=True, help="Image height (pixels).")
@click.option("--disparity-sigma-px", type=float, default=0.25, show_default=True,
              help="1-sigma disparity error (pixels).")
@click.option("--max-depth-error-m", type=float, help="Also give the range where the depth error reaches this.")
@click.option("--range-m", "ranges_m", type=float, multiple=True,
              help="A range to tabulate (m); repeat it. Default 1, 2, 5, 10, 12, 20.")
@click.option("--json", "as_json", is_flag=True)
@reports_errors
def rig_design_command(baseline_m, focal_mm, pixel_um, width_px, height_px, disparity_sigma_px,
                       max_depth_error_m, ranges_m, as_json):
    """Stereo rig design (Rovira-Mas section 4): field of view, overlap, disparity, depth error."""
    from mri3d.terrain.rig_design import DEFAULT_RANGES_M, rig_design

    out = rig_design(baseline_m, focal_mm, pixel_um, width_px, height_px, disparity_sigma_px,
                     max_depth_error_m, ranges_m or DEFAULT_RANGES_M)
    if as_json:
        echo_json(out)
        return
    click.echo(f"baseline {out['baseline_m']:g} m, focal {out['focal_mm']:g} mm = {out['focal_px']:.1f} px, "
               f"{width_px}x{height_px} px of {out['pixel_um']:g} um, disparity sigma {out['disparity_sigma_px']:g} px")
    click.echo(f"  field of view: {out['hfov_deg']:.2f} deg horizontal, {out['vfov_deg']:.2f} vertical, "
               f"{out['dfov_deg']:.2f} diagonal")
    click.echo(f"  seen by both cameras from {out['min_overlap_range_m']:.3f} m")
    if out["max_range_m"] is not None:
        click.echo(f"  depth error reaches {out['max_depth_error_m']:g} m at {out['max_range_m']:.2f} m")
    click.echo(f"  {'range m':>8} {'disp px':>9} {'dZ m':>9} {'dZ %':>7} {'width m':>8} {'stereo m':>9} {'height m':>9}")
    for r in out["ranges"]:
        flag = "" if r["in_stereo_field"] else "  (not seen by both)"
        if r["within_max_error"] is False:
            flag += "  (over max error)"
        click.echo(f"  {r['range_m']:8.2f} {r['disparity_px']:9.2f} {r['depth_error_m']:9.4f} "
                   f"{r['depth_error_pct']:7.3f} {r['field_width_m']:8.3f} {r['stereo_width_m']:9.3f} "
                   f"{r['field_height_m']:9.3f}{flag}")


@terrain.command("grid")
@db_option
@click.option("--out", "out_file", required=True, type=click.Path(dir_okay=False), help="The GeoTIFF to write.")
@click.option("--cell", "cell_m", type=float, required=True, help="Cell size, metres.")
@click.option("--drive", help="Drive name or id (default: the only drive).")
@click.option("--crs", help="The raster's CRS (default: a local transverse Mercator at the project origin).")
@click.option("--box", help="Validity box XMIN,XMAX,YMIN,YMAX,ZMIN,ZMAX in ground coordinates (m).")
@click.option("--camera-height-m", type=float, default=1.5, show_default=True)
@reports_errors
def terrain_grid(db_path, out_file, cell_m, drive, crs, box, camera_height_m):
    """An elevation raster (mean height per cell; min, max and count as well) of a drive's terrain."""
    import tempfile

    from mri3d.terrain.maps import TerrainOptions, build_terrain

    with open_store(db_path) as store:
        drive = drive or only_drive(store)
        with tempfile.TemporaryDirectory() as tmp:
            report = build_terrain(store, drive, Path(tmp) / "cloud.ply",
                                   TerrainOptions(camera_height_m=camera_height_m, box=_box(box), crs=crs),
                                   grid_cell_m=cell_m, grid_path=out_file)
    click.echo(f"wrote {report['files']['grid']} ({report['pairs_used']} pairs, {report['points_written']} points)")
