"""Command line: measurement, check points, resection, relative orientation and audits."""

from __future__ import annotations

import json
import os
from pathlib import Path

import click

from mri3d.cli.common import (DEFAULT_DB, db_option, echo_json, images_dir_option, main, open_store, parse_floats,
                              reports_errors)
from mri3d.errors import InputError

# ---- measurement ---------------------------------------------------------------------

@main.group()
def measure():
    """Measure points, distances, heights and areas in stored images (pixels: (u, v) = (column, row))."""


def _print_point(label: str, p: dict) -> None:
    pos, s = p["position"], p["sigma_enu_m"]
    click.echo(f"{label}: lat {pos['lat_deg']:.8f}  lon {pos['lon_deg']:.8f}  h {pos['h_m']:.3f} m (ellipsoidal)")
    click.echo("   enu " + "  ".join(f"{v:10.3f}" for v in pos["enu_m"]) + " m   sigma "
               + " ".join(f"{v:.3f}" for v in s) + " m (image only "
               + " ".join(f"{v:.3f}" for v in p["sigma_image_only_enu_m"]) + ")")
    if "crs_xyz" in pos:
        click.echo(f"   {pos['crs']} " + "  ".join(f"{v:.3f}" for v in pos["crs_xyz"]))
    extra = []
    if p.get("match_score") is not None:
        extra.append(f"match NCC {p['match_score']:.3f}")
    if "y_parallax_px" in p:
        extra.append(f"y-parallax {p['y_parallax_px']:+.2f} px = {p['y_parallax_m']:+.4f} m")
    extra.append(f"angle {p['intersection_angle_deg']:.2f} deg")
    extra.append("range " + "/".join(f"{r:.2f}" for r in p["range_m"]) + " m")
    click.echo("   " + ", ".join(extra))


def _pixel(text: str, field: str) -> list[float]:
    return list(parse_floats(text, 2, field))


@measure.command("point")
@click.argument("pair_id", type=int)
@click.argument("left_px")
@db_option
@click.option("--right-px", help="U,V of the conjugate in the right image (default: matched).")
@click.option("--sigma-px", type=float, help="Image noise, pixels (default: the matcher's estimate).")
@click.option("--crs", help="Also give the point in this CRS, e.g. EPSG:32632.")
@click.option("--json", "as_json", is_flag=True)
@reports_errors
def measure_point(pair_id, left_px, db_path, right_px, sigma_px, crs, as_json):
    """The point at LEFT_PX (U,V) of pair PAIR_ID, by matching and intersecting."""
    from mri3d.measure import rays

    with open_store(db_path) as store:
        point = rays.measure_in_pair(store, pair_id, _pixel(left_px, "left_px"),
                                  _pixel(right_px, "right_px") if right_px else None, sigma_px)
        result = rays.point_json(point, crs)
    echo_json(result) if as_json else _print_point("point", result)


@measure.command("points")
@click.argument("observations", nargs=-1, required=True)
@db_option
@click.option("--sigma-px", type=float)
@click.option("--crs")
@click.option("--json", "as_json", is_flag=True)
@reports_errors
def measure_points(observations, db_path, sigma_px, crs, as_json):
    """n-ray intersection: OBSERVATIONS as IMAGE_ID:U,V (two or more)."""
    from mri3d.measure import rays

    parsed = []
    for k, text in enumerate(observations):
        image_id, sep, px = text.partition(":")
        if not sep or not image_id.isdigit():
            raise InputError("must be IMAGE_ID:U,V", f"observations[{k}]")
        parsed.append({"image_id": int(image_id), "px": _pixel(px, f"observations[{k}].px")})
    with open_store(db_path) as store:
        result = rays.point_json(rays.measure_observations(store, parsed, sigma_px), crs)
    echo_json(result) if as_json else _print_point("point", result)


@measure.command("distance")
@click.argument("pair_id", type=int)
@click.argument("a_px")
@click.argument("b_px")
@db_option
@click.option("--json", "as_json", is_flag=True)
@reports_errors
def measure_distance(pair_id, a_px, b_px, db_path, as_json):
    """Distance and height difference between two points A_PX, B_PX (U,V) of one pair's left image."""
    from mri3d.measure import rays

    with open_store(db_path) as store:
        a = rays.measure_in_pair(store, pair_id, _pixel(a_px, "a_px"))
        b = rays.measure_in_pair(store, pair_id, _pixel(b_px, "b_px"))
        result = {"a": rays.point_json(a), "b": rays.point_json(b), **rays.distance(a, b)}
    if as_json:
        echo_json(result)
        return
    _print_point("a", result["a"])
    _print_point("b", result["b"])
    click.echo(f"distance {result['distance_m']:.4f} m +- {result['sigma_distance_m']:.4f} "
               f"(+- {result['sigma_distance_if_uncorrelated_m']:.4f} if the poses were independent); "
               f"horizontal {result['horizontal_distance_m']:.4f} +- {result['sigma_horizontal_distance_m']:.4f} m; "
               f"height difference {result['height_difference_m']:+.4f} +- {result['sigma_height_difference_m']:.4f} m")


@measure.command("polygon")
@click.argument("pair_id", type=int)
@click.argument("vertices", nargs=-1, required=True)
@db_option
@click.option("--open", "is_open", is_flag=True, help="A polyline (length) instead of a polygon (area).")
@click.option("--json", "as_json", is_flag=True)
@reports_errors
def measure_polygon(pair_id, vertices, db_path, is_open, as_json):
    """Area and perimeter of the polygon through VERTICES (U,V in the left image of PAIR_ID)."""
    from mri3d.measure import rays

    with open_store(db_path) as store:
        points = [rays.measure_in_pair(store, pair_id, _pixel(v, f"vertices[{k}]")) for k, v in enumerate(vertices)]
        result = {"points": [rays.point_json(p) for p in points], **rays.polygon(points, not is_open)}
    if as_json:
        echo_json(result)
        return
    for k, p in enumerate(result["points"]):
        _print_point(f"vertex {k}", p)
    for key, value in result.items():
        if key != "points" and not key.startswith("sigma_"):
            click.echo(f"{key} {value:.4f} +- {result['sigma_' + key]:.4f}")


@measure.command("monoplot")
@click.argument("image_id", type=int)
@click.argument("px")
@db_option
@click.option("--terrain-map", "terrain_map_id", type=int,
              help="The terrain map whose grid is the DSM (default: the drive's newest map with a grid).")
@click.option("--dsm", "dsm_file", type=click.Path(dir_okay=False, exists=True),
              help="A DSM GeoTIFF instead (any CRS mapped by PROJ; heights as --dsm-heights says).")
@click.option("--dsm-heights", type=click.Choice(["ellipsoidal", "enu"]), default="ellipsoidal", show_default=True,
              help="What the --dsm band holds: WGS 84 ellipsoidal heights, or the project frame's ENU up.")
@click.option("--sigma-dsm-m", type=float, help="The DSM's 1-sigma height error, metres (default 0.10).")
@click.option("--sigma-px", type=float, help="The pixel's 1-sigma, pixels (default 0.5).")
@click.option("--max-range-m", type=float, help="How far along the ray to look, metres (default 200).")
@click.option("--json", "as_json", is_flag=True)
@reports_errors
def measure_monoplot(image_id, px, db_path, terrain_map_id, dsm_file, dsm_heights, sigma_dsm_m, sigma_px,
                     max_range_m, as_json):
    """The point at PX (U,V, raw pixel) of image IMAGE_ID where its ray meets a terrain model (monoplotting)."""
    from mri3d.catalog import project_frame
    from mri3d.measure.rays import load_camera
    from mri3d.terrain import monoplot

    if dsm_file and terrain_map_id is not None:
        raise InputError("give --terrain-map or --dsm, not both", "dsm")
    with open_store(db_path) as store:
        dsm = None
        if dsm_file:
            frame = project_frame(store, load_camera(store, image_id).project_id)
            dsm = monoplot.Dsm(dsm_file, frame, dsm_heights)
        result = monoplot.monoplot(store, image_id, _pixel(px, "px"), terrain_map_id, dsm, sigma_px, sigma_dsm_m,
                                   max_range_m)
    if as_json:
        echo_json(result)
        return
    pos = result["position"]
    click.echo(f"point: lat {pos['lat_deg']:.8f}  lon {pos['lon_deg']:.8f}  h {pos['h_m']:.3f} m (ellipsoidal)")
    click.echo("   enu " + "  ".join(f"{v:10.3f}" for v in pos["enu_m"]) + " m   sigma "
               + " ".join(f"{v:.3f}" for v in result["sigma_enu_m"]) + " m (pixel only "
               + " ".join(f"{v:.3f}" for v in result["sigma_pixel_only_enu_m"]) + ", DSM only "
               + " ".join(f"{v:.3f}" for v in result["sigma_dsm_only_enu_m"]) + ")")
    click.echo(f"   range {result['range_m']:.2f} m, incidence {result['incidence_deg']:.1f} deg, slope "
               f"{result['slope_deg']:.1f} deg, DSM: {result['dsm']['source']}")


@main.command("accuracy")
@click.argument("checkpoints", type=click.Path(dir_okay=False))
@db_option
@click.option("--out", "out_dir", type=click.Path(file_okay=False), help="Write accuracy.json/.csv/.png here.")
@click.option("--json", "as_json", is_flag=True)
@reports_errors
def accuracy(checkpoints, db_path, out_dir, as_json):
    """Check-point accuracy (Liu Tables 1-2): measure each check point and compare with its true coordinates."""
    from mri3d.measure.accuracy import accuracy_table, load_checkpoints, write_outputs

    with open_store(db_path) as store:
        table = accuracy_table(store, load_checkpoints(checkpoints, store))
    files = write_outputs(table, out_dir) if out_dir else {}
    if as_json:
        echo_json({**table, "files": files})
        return
    click.echo(f"{'id':>8} {'dE m':>9} {'dN m':>9} {'dU m':>9} {'range m':>8} {'dE/s':>6} {'dN/s':>6} {'dU/s':>6}")
    for r in table["points"]:
        click.echo(f"{r['id']:>8} " + " ".join(f"{v:9.4f}" for v in r["error_enu_m"])
                   + f" {r['object_distance_m']:8.2f} " + " ".join(f"{v:6.2f}" for v in r["normalised_error"]))
    s = table["summary"]
    for name in ("mean_m", "rms_m", "max_abs_m"):
        click.echo(f"{name:>8} " + " ".join(f"{s[name][a]:9.4f}" for a in "enu"))
    click.echo(f"{s['count']} points, RMS 3D {s['rms_3d_m']:.4f} m, mean NEES {s['mean_nees']:.2f}; "
               f"{len(s['refused'])} refused")
    for item in s["refused"]:
        click.echo(f"  refused {item['id']}: {item['reason']}")
    for kind, path in files.items():
        click.echo(f"wrote {path}")


@main.command("resect")
@click.argument("control_points", type=click.Path(dir_okay=False))
@click.option("--image", "image_name", required=True, help="The image's name in the gcp_list file.")
@click.option("--camera", "camera_file", type=click.Path(dir_okay=False),
              help='JSON {"K": 3x3, "size": [w, h], "dist": [...]} of a photo that is not stored.')
@click.option("--image-id", type=int, help="Resect this stored image instead, with its own camera (needs --db).")
@click.option("--db", "db_path", type=click.Path(dir_okay=False),
              default=lambda: os.environ.get("MRI3D_DB", DEFAULT_DB), show_default="$MRI3D_DB or ./mri3d.sqlite")
@images_dir_option
@click.option("--apply", is_flag=True, help="With --image-id: make the resection the image's current pose.")
@click.option("--force", is_flag=True, help="With --apply: apply even a move the poses' sigmas do not explain (chi-square, 99 %).")
@click.option("--sigma-px", default=1.0, show_default=True, help="Image noise of the control point pixels.")
@click.option("--estimate-focal", is_flag=True, help="Estimate the focal length with the pose (>= 5 points).")
@click.option("--exclude", multiple=True, help="Leave out this control point (a blunder); repeatable.")
@click.option("--json", "as_json", is_flag=True)
@reports_errors
def resect_command(control_points, image_name, camera_file, image_id, db_path, apply, force, sigma_px,
                   estimate_focal, exclude, as_json):
    """Space resection of one photo from control points: a gcp_list.txt (OpenDroneMap/OpenSfM) or a CSV."""
    from mri3d.cli.poses import local_user
    from mri3d.quality.resection import read_control_points, resect_photo, resect_stored_image, without

    crs, by_image = read_control_points(control_points)
    if image_name not in by_image:
        raise InputError(f"no control points for {image_name!r} (images: {sorted(by_image)})", "image")
    by_image[image_name] = without(by_image[image_name], exclude)
    if (camera_file is None) == (image_id is None):
        raise InputError("give either --camera or --image-id", "camera")
    if image_id is not None:
        with open_store(db_path) as store:
            out = resect_stored_image(store, image_id, by_image[image_name], crs, sigma_px, apply, force=force,
                                      by=local_user())
    else:
        try:
            camera = json.loads(Path(camera_file).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(f"cannot read {camera_file}: {exc}", "camera") from exc
        out = resect_photo(camera, by_image[image_name], crs, sigma_px=sigma_px, estimate_focal=estimate_focal)
    if as_json:
        echo_json(out)
        return
    p, a, s = out["position"], out["attitude_deg"], out["sigma"]
    click.echo(f"{image_name}: {out['control_points']} control points, sigma0 {out['sigma0_px']:.2f} px, "
               f"{out['iterations']} iterations" + (f", focal {out['focal_px']:.1f} +- {out['focal_sigma_px']:.1f} px"
                                                  if out["focal_px"] else ""))
    click.echo(f"  lat {p['lat_deg']:.8f}  lon {p['lon_deg']:.8f}  h {p['h_m']:.3f} m   sigma "
               + " ".join(f"{v:.3f}" for v in s["enu_m"]) + " m")
    click.echo(f"  omega {a['omega']:.3f}  phi {a['phi']:.3f}  kappa {a['kappa']:.3f} deg   sigma "
               + " ".join(f"{v:.3f}" for v in s["attitude_deg"]) + " deg")
    click.echo("  DOP " + "  ".join(f"{k} {v:.4f}" for k, v in out["dop"].items()))
    if "move" in out:
        from mri3d.quality.pose_history import describe_move

        click.echo(f"  moves image {out['image_id']} by {describe_move(out['move'])}"
                   + ("  <- beyond the stated sigmas (chi-square 6 dof, 99 %)" if out["move"]["beyond_sigma"] else "")
                   + (f"; applied as pose {out['pose_id']}" if out["applied"] else "; not applied"))
    for r in out["residuals_px"]:
        flag = "  <- blunder" if r["id"] in out["blunders"] else ""
        click.echo(f"  {r['id']:>32}  v {r['residual_px'][0]:+7.2f} {r['residual_px'][1]:+7.2f} px  "
                   f"w {max(map(abs, r['standardized'])):5.2f}{flag}")


@main.command("audit")
@db_option
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Directory for audit.json, report.html and the plots (a subdirectory per drive for several).")
@click.option("--drive", help="Drive name or id (default: every drive).")
@click.option("--max-rms-px", default=1.0, show_default=True, help="Fail a pair above this RMS y-parallax.")
@click.option("--min-tie-points", default=50, show_default=True, help="Fail a pair with fewer tie points.")
@click.option("--max-sigma-h-m", default=3.0, show_default=True, help="Fail a pair above this horizontal pose sigma.")
@click.option("--progress/--no-progress", default=True, show_default=True, help="A progress bar on stderr.")
@reports_errors
def audit_command(db_path, out_dir, drive, max_rms_px, min_tie_points, max_sigma_h_m, progress):
    """Quality audit (y-parallax, DOP, pose sigmas) of the stored pairs, as a report."""
    from mri3d.adjust.service import adjustment_summary
    from mri3d.quality import audit
    from mri3d.quality.audit_report import write_report

    thresholds = audit.Thresholds(max_rms_px, min_tie_points, max_sigma_h_m)
    with open_store(db_path) as store:
        drives = [drive] if drive else audit.drive_names(store)
        if not drives:
            raise InputError("the database holds no drive", "drive")
        for name in drives:
            result = audit.audit_drive(store, name, thresholds, progress=progress)
            result["adjustment"] = adjustment_summary(store, result["drive"]["id"], exposures=True)
            if not result["pairs"]:
                click.echo(f"drive {result['drive']['name']}: no pairs, no report")
                continue
            target = Path(out_dir) if len(drives) == 1 else Path(out_dir) / result["drive"]["name"]
            paths = write_report(result, target)
            s = result["summary"]
            pdop = ", ".join(f"{r} m: {v:.3g}" for r, v in s["pdop_median_by_range_m"].items() if v is not None)
            click.echo(f"drive {result['drive']['name']}: {s['pairs']} pairs, {s['failing']} failing; "
                       f"y-parallax median {s['y_parallax_median_abs_px']['median']:.3f} px, "
                       f"RMS median {s['y_parallax_rms_px']['median']:.3f} px; PDOP {pdop}")
            for f in result["failing_pairs"]:
                click.echo(f"  pair {f['pair_id']} fails: {'; '.join(f['reasons'])}")
            for key, path in paths.items():
                click.echo(f"  {key}: {path}")


@main.command("relative-orientation")
@click.argument("pair_id", type=int)
@db_option
@click.option("--json", "as_json", is_flag=True)
@reports_errors
def relative_orientation_command(pair_id, db_path, as_json):
    """Relative orientation of a stored pair from SIFT tie points: has the rig's calibration drifted?"""
    from mri3d.quality.relative_orientation import pair_relative_orientation

    with open_store(db_path) as store:
        out = pair_relative_orientation(store, pair_id)
    if as_json:
        echo_json(out)
        return
    stored, estimated = out["y_parallax_stored"], out["y_parallax_estimated"]
    click.echo(f"pair {pair_id}: {out.get('tie_points')} tie points, {out.get('inliers')} inliers, "
               f"sigma0 {out['sigma0_px']:.3f} px")
    click.echo(f"  y-parallax, stored calibration:    median {stored['median_abs_px']:.3f} px, "
               f"RMS {stored['rms_px']:.3f} px")
    click.echo(f"  y-parallax, estimated orientation: median {estimated['median_abs_px']:.3f} px, "
               f"RMS {estimated['rms_px']:.3f} px")
    click.echo(f"  calibration ok: {out['calibration_ok']} ({out['rule']})")
