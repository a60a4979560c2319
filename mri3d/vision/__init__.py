"""Image geometry and matching on arrays: rectification of a pair, SIFT features, area-based stereo
matching of one point, dense disparity. No storage and no poses.

May import ``mri3d.frames`` and ``mri3d.errors``.
"""
