"""Least-squares photogrammetry on numpy arrays, installed as ``mri3d.adjustment``: intersection,
resection, relative orientation, DOP. Imports nothing of the rest of mri3d.
"""
