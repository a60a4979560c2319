"""Is the geometry good? Space resection from control points, relative orientation of a pair from its
tie points, y-parallax and DOP audits of pairs and drives with their HTML/PNG report, a drive's map.

May import ``mri3d.measure``, ``mri3d.vision``, ``mri3d.catalog``, ``mri3d.frames``, ``mri3d.adjustment``,
``mri3d.db``, ``mri3d.errors``.
"""
