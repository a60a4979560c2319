"""Least-squares photogrammetry on numpy arrays, installed as ``mri3d.adjustment``: intersection,
resection, relative orientation, DOP, and the gtsam bundle of a drive with its GNSS/INS (``bundle``:
navigation bias, mount self-calibration, control points), on one SO(3) exp/log (``so3``) and one
Gauss-Newton loop (``gauss_newton``), with their errors (``errors``). May import numpy, scipy, OpenCV
(the resection's EPnP start) and gtsam; imports nothing of the rest of mri3d.
"""
