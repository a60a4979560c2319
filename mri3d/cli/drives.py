"""Command line: ingest drives, list and show the stored pairs and images, draw a drive's map."""

from __future__ import annotations

import json
from pathlib import Path

import click

from mri3d.cli.common import db_option, echo_json, main, open_store, parse_floats, reports_errors
from mri3d.errors import InputError

# ---- ingest -------------------------------------------------------------------------

@main.group()
def ingest():
    """Store a drive: a KITTI raw drive or an mri3d manifest."""


def _print_report(report, as_json: bool) -> None:
    summary = report.summary()
    if as_json:
        echo_json(summary)
        return
    click.echo(f"drive {summary['drive']} (id {summary['drive_id']}): stored {summary['stored']} new, "
               f"{summary['already_stored']} already stored, skipped {summary['skipped']}")
    for reason, n in summary["skipped_by_reason"].items():
        click.echo(f"  skipped {n} x {reason}")
    for item in summary["skipped_items"]:
        click.echo(f"  - frame {item['frame']}: {item['reason']}")


@ingest.command("kitti")
@click.argument("drive_dir", type=click.Path(file_okay=False))
@db_option
@click.option("--gray", is_flag=True, help="Use the gray pair (image_00/01) instead of colour (image_02/03).")
@click.option("--geoid-grid", type=click.Path(dir_okay=False), help="Geoid grid file for OXTS heights (EGM96).")
@click.option("--height-datum", default="EGM96", show_default=True,
              type=click.Choice(["EGM96", "EGM2008", "ellipsoidal"]), help="Datum of the OXTS altitudes.")
@click.option("--project", default="default", show_default=True)
@click.option("--max-gap-s", default=1.0, show_default=True, help="Longest trajectory gap to interpolate across.")
@click.option("--features/--no-features", default=True, show_default=True,
              help="Store SIFT features, landmarks and retrieval vectors with each pair (relocalisation); "
                   "without, `mri3d index` adds them later.")
@click.option("--sigma-lever-arm-m", default=0.02, show_default=True, type=click.FloatRange(min=0.0),
              help="1-sigma of the calibration's lever arms (each IMU axis), metres.")
@click.option("--sigma-boresight-deg", default=0.1, show_default=True, type=click.FloatRange(min=0.0),
              help="1-sigma of the calibration's boresight (each IMU axis), degrees; the prior of "
                   "`mri3d adjust --calibrate boresight`.")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@reports_errors
def ingest_kitti(drive_dir, db_path, gray, geoid_grid, height_datum, project, max_gap_s, features,
                 sigma_lever_arm_m, sigma_boresight_deg, as_json):
    """Ingest a KITTI raw *_sync DRIVE_DIR (its date folder holds the calib files)."""
    from mri3d.ingest.drive import ingest as run_ingest
    from mri3d.ingest.kitti import kitti_source
    from mri3d.pose.trajectory import Gates

    source = kitti_source(drive_dir, gray=gray, geoid_grid=geoid_grid, height_datum=height_datum,
                          sigma_lever_arm_m=sigma_lever_arm_m, sigma_boresight_deg=sigma_boresight_deg)
    with open_store(db_path, create=True) as store:
        report = run_ingest(store, source, project, Gates(max_gap_s=max_gap_s), progress=not as_json,
                            features=features)
        _save_retrieval_index(store, features)
    _print_report(report, as_json)


def _save_retrieval_index(store, features: bool) -> None:
    """Bring the relocalisation index saved beside the database up to date, so that a server started next
    answers its first relocalisation without decoding every vector (mri3d.relocalize.retrieval)."""
    if features:
        from mri3d.relocalize.retrieval import index_for

        index_for(store)


@ingest.command("manifest")
@click.argument("manifest_file", type=click.Path(dir_okay=False))
@db_option
@click.option("--geoid-grid", type=click.Path(dir_okay=False), help="Geoid grid file (overrides the manifest's).")
@click.option("--project", default="default", show_default=True)
@click.option("--max-gap-s", default=1.0, show_default=True)
@click.option("--features/--no-features", default=True, show_default=True,
              help="Store SIFT features, landmarks and retrieval vectors with each pair (relocalisation); "
                   "without, `mri3d index` adds them later.")
@click.option("--json", "as_json", is_flag=True)
@reports_errors
def ingest_manifest(manifest_file, db_path, geoid_grid, project, max_gap_s, features, as_json):
    """Ingest a drive or photo set described by an mri3d manifest (README "Manifest format")."""
    from mri3d.ingest.drive import ingest as run_ingest
    from mri3d.ingest.manifest import load_manifest
    from mri3d.pose.trajectory import Gates

    source = load_manifest(manifest_file, geoid_grid)
    with open_store(db_path, create=True) as store:
        report = run_ingest(store, source, project, Gates(max_gap_s=max_gap_s), progress=not as_json,
                            features=features)
        _save_retrieval_index(store, features)
    _print_report(report, as_json)


@main.command("manifest-karlsruhe")
@click.argument("sequence_dir", type=click.Path(file_okay=False))
@click.option("--out", "out_file", required=True, type=click.Path(dir_okay=False))
@click.option("--geoid-grid", type=click.Path(dir_okay=False))
@reports_errors
def manifest_karlsruhe(sequence_dir, out_file, geoid_grid):
    """Write a manifest for a Karlsruhe stereo sequence folder (calib.txt, *_Images/)."""
    from mri3d.sources.karlsruhe import manifest_from_sequence

    manifest = manifest_from_sequence(sequence_dir, out_file, geoid_grid=geoid_grid)
    Path(out_file).write_text(json.dumps(manifest, indent=1) + "\n")
    click.echo(f"wrote {out_file} with {len(manifest['pairs'])} pairs")


# ---- queries ------------------------------------------------------------------------

def listing_options(fn):
    for option in reversed([
        click.option("--near", help="LAT,LON in degrees."),
        click.option("--radius-m", type=float, help="Search radius around --near, metres."),
        click.option("--bbox", help="MIN_LON,MIN_LAT,MAX_LON,MAX_LAT in degrees."),
        click.option("--drive", help="Drive name or id."),
        click.option("--limit", default=20, show_default=True),
        click.option("--offset", default=0, show_default=True),
        click.option("--json", "as_json", is_flag=True),
        click.option("--geojson", "as_geojson", is_flag=True,
                     help="Print the page as an RFC 7946 FeatureCollection (what GET ...?format=geojson gives)."),
    ]):
        fn = option(fn)
    return db_option(fn)


def _listing(kind: str, db_path, near, radius_m, bbox, drive, limit, offset, as_json, as_geojson, sees=None,
             max_range_m=None):
    if sees is None and max_range_m is not None:
        raise InputError("goes with --sees", "max_range_m")
    if sees is not None and (near or bbox):
        raise InputError("cannot be combined with --near or --bbox (--max-range-m bounds the search)", "sees")
    near, bbox = parse_floats(near, 2, "near"), parse_floats(bbox, 4, "bbox")
    with open_store(db_path) as store:  # a --db typo is said before numpy, pyproj and the catalogue load
        from mri3d import catalog, geojson

        q = catalog.PairQuery(near=near, radius_m=radius_m, bbox=bbox, drive=drive, limit=limit, offset=offset)
        if sees is not None:
            from mri3d.measure import visibility  # OpenCV and the measurement stack: only for --sees

            lat, lon, h = parse_floats(sees, 3, "sees")
            result = visibility.images_seeing(store, lat, lon, h, max_range_m or visibility.DEFAULT_RANGE_M,
                                              drive, limit, offset)
        else:
            result = (catalog.list_pairs if kind == "pair" else catalog.list_images)(store, q)
    if as_geojson:
        echo_json(geojson.listing({**result, "next": None}, kind))
        return
    if as_json:
        echo_json(result)
        return
    shown = f", showing {len(result['items'])} from {offset}" if result["total"] else ""
    click.echo(f"{result['total']} {kind}s{shown}")
    for item in result["items"]:
        label = f"frame {item['frame']}" if kind == "pair" else f"{item['camera']:>6} of pair {item['pair_id']}"
        extra = f"  {item['distance_m']:8.2f} m away" if "distance_m" in item else ""
        if "px" in item:
            p = item["predicted"]
            extra = (f"  px ({item['px'][0]:.1f}, {item['px'][1]:.1f})  {item['range_m']:.1f} m  "
                     + (f"pair measures it to {p['sigma_3d_m']:.3f} m (1 sigma, 3D)" if p and "sigma_3d_m" in p
                        else "its pair cannot measure it"))
        click.echo(f"  {kind} {item['id']:>6}  {label}  t={item['time_since_origin_s']:.6f} s  "
                   f"lat {item['lat_deg']:.8f}  lon {item['lon_deg']:.8f}{extra}")


@main.command("pairs")
@listing_options
@reports_errors
def pairs(**kwargs):
    """List stored pairs (nearest first with --near), optionally near a point or inside a box."""
    _listing("pair", **kwargs)


@main.command("images")
@listing_options
@click.option("--sees", help="LAT,LON,H: only the images whose camera sees this point (WGS 84 degrees, "
                             "ellipsoidal metres), with its pixel and the pair's predicted precision, best first.")
@click.option("--max-range-m", type=float, help="With --sees: largest camera-to-point distance, metres "
                                                "(default 100).")
@reports_errors
def images(**kwargs):
    """List stored images, of pairs or not, like `pairs`; with --sees, those that see a point."""
    _listing("image", **kwargs)


def _print_camera(name: str, cam: dict) -> None:
    p, a, s = cam["position"], cam["attitude_deg"], cam["sigma"]
    click.echo(f"  {name} image {cam['id']} ({cam['camera']['name']}, {cam['pose_source']} pose)")
    click.echo(f"    lat {p['lat_deg']:.8f} deg  lon {p['lon_deg']:.8f} deg  h {p['h_m']:.3f} m (ellipsoidal)")
    click.echo("    enu  " + "  ".join(f"{v:10.3f}" for v in p["enu_m"]) + " m   sigma "
               + " ".join(f"{v:.3f}" for v in s["enu_m"]) + " m, "
               + " ".join(f"{v:.2f}" for v in s["attitude_deg"]) + " deg")
    click.echo(f"    roll {a['roll']:8.3f}  pitch {a['pitch']:8.3f}  yaw {a['yaw']:8.3f} deg   "
               f"omega {a['omega']:8.3f}  phi {a['phi']:8.3f}  kappa {a['kappa']:8.3f} deg")
    if "crs_xyz" in p:
        click.echo(f"    {p['crs']}  " + "  ".join(f"{v:.3f}" for v in p["crs_xyz"]))


@main.command("pair")
@click.argument("pair_id", type=int)
@db_option
@click.option("--crs", help="Also give the camera positions in this CRS, e.g. EPSG:32632.")
@click.option("--json", "as_json", is_flag=True)
@reports_errors
def pair(pair_id, db_path, crs, as_json):
    """Show one stored pair with both camera poses."""
    from mri3d.catalog import pair_json

    with open_store(db_path) as store:
        result = pair_json(store, pair_id, crs=crs)
    if as_json:
        echo_json(result)
        return
    t = result["time"]
    click.echo(f"pair {result['id']}  drive {result['drive']}  frame {result['frame']}  "
               f"t={t['origin_s']}+{t['since_origin_s']:.9f} s ({t['scale']})  baseline {result['baseline_m']:.4f} m")
    _print_camera("left ", result["left"])
    _print_camera("right", result["right"])


@main.command("image")
@click.argument("image_id", type=int)
@db_option
@reports_errors
def image(image_id, db_path):
    """Show one stored image and its pose as JSON."""
    from mri3d.catalog import image_json

    with open_store(db_path) as store:
        echo_json(image_json(store, image_id))


@main.command("info")
@db_option
@reports_errors
def info(db_path):
    """Counts of what the database holds."""
    with open_store(db_path) as store:
        echo_json({"db": store.location, **store.counts()})


@main.command("map")
@db_option
@click.option("--out", "out_file", required=True, type=click.Path(dir_okay=False), help="PNG file to write.")
@click.option("--drive", help="Drive name or id (default: all).")
@reports_errors
def map_(db_path, out_file, drive):
    """Draw the stored pairs' camera positions, headings and 1-sigma ellipses as a PNG."""
    from mri3d.quality.track_plot import plot_drive

    with open_store(db_path) as store:
        try:
            path = plot_drive(store, out_file, drive)
        except ValueError as exc:
            raise InputError(str(exc), "drive") from exc
    click.echo(f"wrote {path}")
