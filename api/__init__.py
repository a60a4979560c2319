"""The HTTP API (APIFlask), installed as ``mri3d.api``: parse, validate, call a service, serialise.
No math and no SQL: views call the services of ``mri3d`` (catalog, measure, quality, relocalize,
terrain) and open storage only through ``mri3d.storage``. Never imports ``mri3d.db`` or
``mri3d.adjustment``; only the command line's ``serve`` imports it.
"""
