"""Global coloured 3D terrain maps (Rovira-Mas): camera -> ground -> ENU frames, dense stereo of the
stored pairs, grids condensed chunk by chunk, streaming PLY/LAS/GeoTIFF writers, and stereo rig design.

May import ``mri3d.measure``, ``mri3d.vision``, ``mri3d.catalog``, ``mri3d.frames``, ``mri3d.db``, ``mri3d.errors``.
"""
