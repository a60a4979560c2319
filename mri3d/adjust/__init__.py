"""Integrated sensor orientation of a drive (issue 12): tie points across the drive's exposures
chained into tracks (``tracks``), the bundle's inputs assembled from the stored direct poses,
cameras, features and control points (``problem``), and the service that runs
``mri3d.adjustment.bundle`` and stores its answer.

May import ``mri3d.relocalize``, ``mri3d.quality``, ``mri3d.measure``, ``mri3d.vision``, ``mri3d.catalog``,
``mri3d.pose``, ``mri3d.frames``, ``mri3d.adjustment``, ``mri3d.db``, ``mri3d.errors``.
"""
