"""Command line: features, landmarks and retrieval vectors of the stored images; relocalising a new photo.
"""

from __future__ import annotations

import json
from pathlib import Path

import click

from mri3d.cli.common import db_option, echo_json, main, open_store, reports_errors
from mri3d.errors import InputError


@main.command("index")
@db_option
@click.option("--progress/--no-progress", default=True, show_default=True)
@reports_errors
def index_command(db_path, progress):
    """Add SIFT features, 3D landmarks and retrieval vectors to every stored image that lacks them
    (ingest stores them already; this brings older databases up to date)."""
    from mri3d.relocalize.index import index_images
    from mri3d.relocalize.retrieval import index_for

    with open_store(db_path) as store:
        done = index_images(store, progress=progress)
        index_for(store)  # and the index saved beside the database (mri3d.relocalize.retrieval)
    click.echo(f"indexed: features for {done['features']} images, landmarks for {done['landmarks']}, "
               f"retrieval vectors for {done['vectors']}")


@main.command("relocalize")
@click.argument("photo", type=click.Path(dir_okay=False))
@db_option
@click.option("--camera", "camera_file", type=click.Path(dir_okay=False),
              help='JSON {"K": 3x3, "dist": [...]}; without it the EXIF focal length is refined, or the focal '
                   'length is estimated.')
@click.option("--near", nargs=3, type=float, metavar="LAT LON RADIUS_M",
              help="search only stored images within RADIUS_M of (LAT, LON); default: the photo's EXIF GNSS.")
@click.option("--no-exif", is_flag=True, help="ignore the photo's EXIF (focal length and GNSS).")
@click.option("--json", "as_json", is_flag=True)
@reports_errors
def relocalize_command(photo, db_path, camera_file, near, no_exif, as_json):
    """Where was PHOTO taken? SIFT against the stored images, PnP, resection."""
    from mri3d.relocalize.query import relocalize

    try:
        data = Path(photo).read_bytes()
        camera = json.loads(Path(camera_file).read_text()) if camera_file else None
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"cannot read the input: {exc}", "photo") from exc
    with open_store(db_path) as store:
        prior = {"lat_deg": near[0], "lon_deg": near[1], "radius_m": near[2]} if near else None
        out = relocalize(store, data, camera=camera, prior=prior, use_exif=not no_exif)
    if as_json:
        echo_json(out)
        return
    p = out["position"]
    click.echo(f"{photo}: lat {p['lat_deg']:.8f}  lon {p['lon_deg']:.8f}  h {p['h_m']:.3f} m   "
               f"{out['inliers']} inliers, reprojection RMS {out['reprojection_rms_px']:.2f} px")
    click.echo("  enu " + "  ".join(f"{v:.3f}" for v in p["enu_m"]) + " m   sigma "
               + " ".join(f"{v:.3f}" for v in out["sigma"]["enu_m"]) + " m")
    a = out["attitude_deg"]
    click.echo(f"  roll {a['roll']:.3f}  pitch {a['pitch']:.3f}  yaw {a['yaw']:.3f} deg   sigma "
               + " ".join(f"{v:.3f}" for v in out["sigma"]["attitude_deg"]) + " deg")
    click.echo(f"  focal {out['focal_px']:.1f} px ({out['camera_source']}{', estimated' if out['focal_estimated'] else ''})"
               f"   from {len(out['agreeing_images'])} agreeing stored images "
               + ", ".join(str(i) for i in out["agreeing_images"]))
