"""The images as a GPS: what every stored image needs for it (``index``: features, 3D landmarks
(``landmarks``), a VLAD retrieval vector (``retrieval``)) and the query that finds where a new photo
was taken (``query``), with its covariance and its refusals.

May import ``mri3d.quality``, ``mri3d.measure``, ``mri3d.vision``, ``mri3d.sources``, ``mri3d.catalog``,
``mri3d.frames``, ``mri3d.adjustment``, ``mri3d.db``, ``mri3d.errors``.
"""
