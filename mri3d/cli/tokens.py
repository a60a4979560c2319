"""Command line: API tokens (``mri3d token create|list|revoke``); the HTTP API's writes need one."""

from __future__ import annotations

import click

from mri3d.cli.common import db_option, echo_json, main, open_store, reports_errors


@main.group("token")
def token():
    """API tokens: the HTTP API's writes need one (Authorization: Bearer <token>)."""


@token.command("create")
@click.argument("name")
@click.option("--role", type=click.Choice(["reader", "editor", "admin"]), default="reader", show_default=True,
              help="reader: reads (when reads are closed); editor: also writes (resection apply, pose restore); "
                   "admin: everything.")
@db_option
@reports_errors
def create_command(name, role, db_path):
    """Create a token called NAME. Its secret is printed once, on stdout, and stored only as its SHA-256."""
    from mri3d.tokens import create_token

    with open_store(db_path) as store:
        out = create_token(store, name, role)
    click.echo(out["secret"])
    click.echo(f"mri3d: token {name!r} ({role}) created; the line above is its secret, shown only this once. "
               f"Send it as the header 'Authorization: Bearer <secret>'.", err=True)


@token.command("list")
@db_option
@click.option("--json", "as_json", is_flag=True)
@reports_errors
def list_command(db_path, as_json):
    """Every token: name, role, when created, and whether it is live or revoked (never the secrets)."""
    from mri3d.tokens import list_tokens

    with open_store(db_path) as store:
        rows = list_tokens(store)
    if as_json:
        echo_json(rows)
        return
    if not rows:
        click.echo("no tokens (create one with: mri3d token create NAME --role editor)")
    for t in rows:
        state = "live" if t["live"] else f"revoked {t['revoked_at']}"
        click.echo(f"{t['id']:>4}  {t['name']:<24} {t['role']:<7} created {t['created_at']}  {state}")


@token.command("revoke")
@click.argument("name")
@db_option
@reports_errors
def revoke_command(name, db_path):
    """Revoke the token called NAME: it stops working at once (the name stays taken)."""
    from mri3d.tokens import revoke_token

    with open_store(db_path) as store:
        revoke_token(store, name)
    click.echo(f"revoked token {name!r}")


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address to bind) is reachable only from this machine."""
    import ipaddress

    name = host.strip("[]").lower()
    if name == "localhost" or name.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False  # a host name other than localhost: assume it is reachable from elsewhere


def exposure_warning(store, host: str) -> str | None:
    """The warning ``mri3d serve`` prints when it binds a non-loopback ``host`` and no live token exists (then
    nobody can write, and with closed reads nobody can read; the API is open to the network), else None."""
    from mri3d.tokens import live_token_count

    if is_loopback(host) or live_token_count(store):
        return None
    return (f"mri3d: WARNING: serving on {host}, reachable from other machines, and the database has no live "
            f"API token: every read is open to the network and nobody can write (resection apply, pose "
            f"restore). Create one with: mri3d token create NAME --role editor")
