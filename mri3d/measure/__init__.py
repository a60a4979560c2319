"""Measuring in stored images: points, distances, heights and areas by intersecting rays, each with its
covariance (``rays``), and check-point accuracy tables (``accuracy``).

May import ``mri3d.vision``, ``mri3d.catalog``, ``mri3d.frames``, ``mri3d.adjustment``, ``mri3d.db``, ``mri3d.errors``.
"""
