"""Frames and datums: geodetic/ECEF/ENU/EPSG coordinates (pyproj), height datums and PROJ's grids,
rotations (roll/pitch/yaw, omega/phi/kappa, quaternions, rigid transforms) and exact time scales.

The ground floor of the domain: imports only ``mri3d.errors``.
"""
