"""Terrain map routes: the maps built, their status and files (``/api/v1/terrain/...``)."""

from __future__ import annotations

from pathlib import Path

from apiflask import APIBlueprint
from flask import send_file

from mri3d.api.context import get_store
from mri3d.errors import NotFoundError, StorageError
from mri3d.terrain import maps

bp = APIBlueprint("terrain", __name__, url_prefix="/api/v1/terrain", tag="terrain")
MEDIA = {"ply": "application/octet-stream", "las": "application/vnd.las", "laz": "application/vnd.laszip",
         "tif": "image/tiff", "png": "image/png"}



@bp.get("/maps")
@bp.doc(summary="Terrain maps built", description="Every map `mri3d terrain build` recorded, newest first: "
        "status, format, CRS, points, pairs used and skipped (with reasons), and its files.")
def list_maps():
    return {"items": maps.maps_json(get_store())}


@bp.get("/maps/<int:map_id>")
@bp.doc(summary="One terrain map's status and files", responses={404: "Unknown map"})
def get_map(map_id: int):
    return maps.maps_json(get_store(), map_id)[0]


@bp.get("/maps/<int:map_id>/files/<kind>")
@bp.doc(summary="A terrain map's file (cloud, grid or picture)", responses={404: "Unknown map or file"})
def get_map_file(map_id: int, kind: str):
    files = maps.maps_json(get_store(), map_id)[0]["files"]
    if kind not in files:
        raise NotFoundError(f"map {map_id} has no {kind!r} file (it has {sorted(files)})", "kind")
    path = Path(files[kind]["path"])
    if not path.is_file():
        raise StorageError(f"the {kind} file of map {map_id} is gone from disk")
    return send_file(path, mimetype=MEDIA.get(path.suffix.lstrip(".").lower(), "application/octet-stream"),
                     download_name=path.name)
