"""Terrain map routes: the maps built, their status and files (``/api/v1/terrain/...``).

Maps are listed without the server's file paths: each file is named by its kind (``cloud``, ``grid``,
``picture``), its file name and size, and is downloaded from ``/terrain/maps/{map_id}/files/{kind}``.
"""

from __future__ import annotations

from apiflask import APIBlueprint, Schema, fields
from flask import send_file

from mri3d.api.context import get_store
from mri3d.terrain import maps

bp = APIBlueprint("terrain", __name__, url_prefix="/api/v1/terrain", tag="terrain")
MEDIA = {"ply": "application/octet-stream", "las": "application/vnd.las", "laz": "application/vnd.laszip",
         "tif": "image/tiff", "png": "image/png"}


class MapFile(Schema):
    name = fields.String(metadata={"description": "The file's name (no directory).", "example": "map.ply"})
    exists = fields.Boolean(metadata={"description": "False when the file has gone from the server's disk."})
    size_bytes = fields.Integer(allow_none=True, metadata={"description": "Null when the file is gone."})


class TerrainMap(Schema):
    id = fields.Integer(metadata={"example": 1})
    drive = fields.String(metadata={"example": "2010_03_09_drive_0023"})
    status = fields.String(metadata={"example": "complete"})
    created_at = fields.String(metadata={"description": "ISO 8601 UTC."})
    format = fields.String(metadata={"example": "ply"})
    crs = fields.String(metadata={"example": "enu (project frame)"})
    points = fields.Integer(allow_none=True)
    pairs_used = fields.Integer(allow_none=True)
    files = fields.Dict(keys=fields.String(), values=fields.Nested(MapFile), metadata={
        "description": "By kind (`cloud`, `grid`, `picture`): download each from `files/{kind}`."})
    pairs_skipped = fields.List(fields.Dict(), metadata={"description": "pair_id, reason_code, reason."})


class TerrainMapItem(TerrainMap):
    """One map of the listing (its own class: a nested schema shared with an output would be named twice)."""


class TerrainMapList(Schema):
    items = fields.List(fields.Nested(TerrainMapItem))


FILE_RESPONSE = {"description": "The file (PLY, LAS/LAZ, GeoTIFF or PNG).",
                 "content": {m: {"schema": {"type": "string", "format": "binary"}}
                             for m in sorted(set(MEDIA.values()))}}


@bp.get("/maps")
@bp.output(TerrainMapList)
@bp.doc(summary="Terrain maps built", description="Every map `mri3d terrain build` recorded, newest first: "
        "status, format, CRS, points, pairs used and skipped (with reasons), and its files.")
def list_maps():
    return {"items": [maps.public_map_json(m) for m in maps.maps_json(get_store())]}


@bp.get("/maps/<int:map_id>")
@bp.output(TerrainMap)
@bp.doc(summary="One terrain map's status and files", responses={404: "Unknown map"})
def get_map(map_id: int):
    return maps.public_map_json(maps.maps_json(get_store(), map_id)[0])


@bp.get("/maps/<int:map_id>/files/<kind>")
@bp.doc(summary="A terrain map's file (cloud, grid or picture)", responses={
    200: FILE_RESPONSE, 404: "Unknown map or file kind", 503: "The file is gone from the server's disk."})
def get_map_file(map_id: int, kind: str):
    path = maps.map_file(get_store(), map_id, kind)
    return send_file(path, mimetype=MEDIA.get(path.suffix.lstrip(".").lower(), "application/octet-stream"),
                     download_name=path.name)
