"""Command line: an image's pose history and restoring an earlier pose (``mri3d pose history|restore``)."""

from __future__ import annotations

import getpass

import click

from mri3d.cli.common import db_option, echo_json, main, open_store, reports_errors


def local_user() -> str:
    """Who runs this command, for the notes of the poses it writes: '<login> (command line)'."""
    try:
        name = getpass.getuser()
    except (KeyError, OSError):  # no $USER/$LOGNAME and no passwd entry (some containers)
        name = "unknown user"
    return f"{name} (command line)"


@main.group("pose")
def pose():
    """An image's pose history; restoring an earlier pose."""


@pose.command("history")
@click.argument("image_id", type=int)
@db_option
@click.option("--json", "as_json", is_flag=True, help="Every pose with its matrices and covariance, as JSON.")
@reports_errors
def history_command(image_id, db_path, as_json):
    """Every pose IMAGE_ID has had, oldest first; '*' marks the current one."""
    from mri3d.quality.pose_history import pose_history

    with open_store(db_path) as store:
        out = pose_history(store, image_id)
    if as_json:
        echo_json(out)
        return
    click.echo(f"image {image_id}: {len(out['poses'])} poses, current {out['current_pose_id']}")
    for p in out["poses"]:
        e, n, u = p["position"]["enu_m"]
        s = p["sigma"]["enu_m"]
        click.echo(f"{'*' if p['current'] else ' '} {p['id']:>6}  {p['source']:<9}  {p['created_at']}  "
                   f"enu {e:.3f} {n:.3f} {u:.3f} m  sigma {max(s):.3f} m  {p['note'] or ''}".rstrip())


@pose.command("restore")
@click.argument("image_id", type=int)
@click.option("--to", "pose_id", type=int, required=True, help="The earlier pose to make current again.")
@db_option
@click.option("--json", "as_json", is_flag=True)
@reports_errors
def restore_command(image_id, pose_id, db_path, as_json):
    """Make IMAGE_ID's earlier pose POSE_ID current again (as a new pose row: the history is kept)."""
    from mri3d.quality.pose_history import describe_move, restore_pose

    with open_store(db_path) as store:
        out = restore_pose(store, image_id, pose_id, by=local_user())
    if as_json:
        echo_json(out)
        return
    click.echo(f"image {image_id}: pose {pose_id} restored as pose {out['pose_id']} ({out['source']}); "
               f"the camera moved by {describe_move(out['move'])}")
