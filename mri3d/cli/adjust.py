"""Command line: adjusting a drive (integrated sensor orientation, ``mri3d adjust``)."""

from __future__ import annotations

import json
from pathlib import Path

import click

from mri3d.cli.common import db_option, echo_json, main, open_store, reports_errors
from mri3d.errors import InputError


def _fmt(value, spec=".3f", unit="") -> str:
    return "n/a" if value is None else f"{value:{spec}}{unit}"


def _print_summary(r: dict) -> None:
    before, after = r["image_residuals_px"]["before"], r["image_residuals_px"]["after"]
    click.echo(f"drive {r['drive']['name']}: {r['exposures']} exposures, {r['observations']} observations "
               f"({r['inlier_observations']} inliers), {r['landmarks']} landmarks; {r['iterations']} iterations, "
               f"sigma0 {_fmt(r['sigma0'])}")
    click.echo(f"  image residual RMS {_fmt(before['rms'])} -> {_fmt(after['rms'])} px, median "
               f"{_fmt(before['median'])} -> {_fmt(after['median'])} px")
    y = r["y_parallax_px"]
    click.echo(f"  y-parallax RMS {_fmt(y['before']['rms'])} -> {_fmt(y['after']['rms'])} px "
               f"({y['after']['count']} left-right observations)")
    pc = r["pose_corrections"]
    click.echo(f"  pose corrections: position median {_fmt(pc['position_m']['median'])} m, max "
               f"{_fmt(pc['position_m']['max'])} m; rotation median {_fmt(pc['rotation_deg']['median'], '.4f')} deg, "
               f"max {_fmt(pc['rotation_deg']['max'], '.4f')} deg")
    b = r.get("bias")
    if b:
        click.echo("  navigation bias (ENU): position " + " ".join(_fmt(v) for v in b["position_m"]) + " m +- "
                   + " ".join(_fmt(v) for v in b["sigma_position_m"]) + "; attitude "
                   + " ".join(_fmt(v, ".4f") for v in b["attitude_deg"]) + " deg +- "
                   + " ".join(_fmt(v, ".4f") for v in b["sigma_attitude_deg"]))
    m = r.get("mount")
    if m:
        det = m["determined"]
        click.echo("  mount correction (IMU axes): lever arm " + " ".join(_fmt(v) for v in m["lever_arm_m"])
                   + " m +- " + " ".join(_fmt(v) for v in m["sigma_lever_arm_m"]) + "; boresight "
                   + " ".join(_fmt(v, ".4f") for v in m["boresight_deg"]) + " deg +- "
                   + " ".join(_fmt(v, ".4f") for v in m["sigma_boresight_deg"]))
        undetermined = [k for k, v in det.items() if not v]
        click.echo("  not determined by the geometry: " + (", ".join(undetermined) if undetermined else "none"))
    for key in ("control", "check"):
        pts = r[key]
        if pts["count"]:
            click.echo(f"  {key} points: {pts['count']}, RMS {_fmt(pts['rms_m'])} m")
    if r.get("refused"):
        click.echo(f"  refused: {r['refused']['reason']}")
    if r["applied"]:
        click.echo(f"  applied: {r['images']} images now have 'adjusted' poses and multi-view landmarks "
                   f"(run {r['run_id']})")
    else:
        click.echo("  not applied (--no-apply): nothing stored")


@main.command("adjust")
@db_option
@click.option("--drive", help="Drive name or id (default: the only drive).")
@click.option("--calibrate", default="",
              help="Also estimate the mount and require these parts of it to be determined: boresight, lever-arm, "
                   "or single components boresight-x|y|z, lever-arm-x|y|z (IMU axes; comma-separated).")
@click.option("--gcp", "gcp_file", type=click.Path(dir_okay=False, exists=True),
              help="Control points file (CSV or gcp_list, as mri3d resect reads).")
@click.option("--check", "check_names", multiple=True, help="Hold this control point out as a check point (repeat).")
@click.option("--window", default=3, show_default=True, type=click.IntRange(min=1),
              help="Match each exposure with the next WINDOW exposures.")
@click.option("--max-tracks", default=2000, show_default=True, type=click.IntRange(min=0),
              help="Keep the longest this many tie-point tracks (0: all).")
@click.option("--apply/--no-apply", default=True, show_default=True,
              help="Store the adjusted poses and landmarks (--no-apply: the report only).")
@click.option("--json", "as_json", is_flag=True, help="Print the whole report as JSON.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), help="Write adjustment.json into this directory.")
@reports_errors
def adjust_command(db_path, drive, calibrate, gcp_file, check_names, window, max_tracks, apply, as_json, out_dir):
    """Adjust a drive: bundle of its stereo exposures with their GNSS/INS poses and tie points, a drive-wide
    navigation bias and optionally the mount (boresight, lever arm); store the adjusted poses."""
    from mri3d.adjust.service import adjust_stored_drive

    with open_store(db_path) as store:
        if drive is None:
            names = store.drive_names()
            if len(names) != 1:
                raise InputError(f"the database holds {len(names)} drives: name one", "drive")
            drive = names[0]
        report = adjust_stored_drive(store, drive, calibrate=calibrate, gcp_file=gcp_file, check_names=check_names,
                                     window=window, max_tracks=max_tracks or None, apply=apply)
    if out_dir:
        path = Path(out_dir) / "adjustment.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(report, indent=2))
    if as_json:
        echo_json(report)
    else:
        _print_summary(report)
        if out_dir:
            click.echo(f"  report: {Path(out_dir) / 'adjustment.json'}")
