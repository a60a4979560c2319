"""Command line: ``mri3d serve``, the composition root: the only module of mri3d that imports the HTTP app."""

from __future__ import annotations

import click

from mri3d.cli.common import db_option, main, open_store, reports_errors


@main.command("serve")
@db_option
@click.option("--host", default="127.0.0.1", show_default=True, help="Interface to bind; loopback unless told.")
@click.option("--port", default=8000, show_default=True)
@click.option("--threads", default=4, show_default=True)
@reports_errors
def serve(db_path, host, port, threads):
    """Serve the HTTP API under waitress."""
    import waitress

    from mri3d.api.app import create_app

    with open_store(db_path) as store:  # create and migrate before the first request
        from mri3d.relocalize.retrieval import index_for

        index_for(store)  # build the relocalisation index now, not in the first query (4 s at 10,000 images)
    click.echo(f"mri3d: serving {db_path} on http://{host}:{port}/api/v1/ (OpenAPI: /api/v1/openapi.json; "
               f"the measuring page: http://{host}:{port}/)")
    waitress.serve(create_app({"DB_PATH": db_path}), host=host, port=port, threads=threads)
