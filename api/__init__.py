"""The HTTP API (APIFlask), installed as ``mri3d.api``: parse, validate, call a service, serialise.
No math and no SQL. May import ``mri3d.catalog``, ``mri3d.measure``, ``mri3d.quality``, ``mri3d.relocalize``,
``mri3d.terrain``, ``mri3d.adjust``, ``mri3d.tokens`` (API tokens), ``mri3d.geojson`` (GeoJSON answers),
``mri3d.stac`` (the STAC API), ``mri3d.storage`` (its only door to storage) and ``mri3d.errors``; never
``mri3d.db`` or ``mri3d.adjustment``. Only the command line's ``mri3d.cli.serve`` imports it.
"""
