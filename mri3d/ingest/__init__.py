"""Storing a drive: gate every exposure on its pose and write each pair whole or not at all (``drive``),
from a KITTI raw drive (``kitti``) or an open JSON manifest (``manifest``); features, landmarks and
retrieval vectors are added in the same transaction through ``mri3d.relocalize.index``.

May import ``mri3d.relocalize``, ``mri3d.sources``, ``mri3d.pose``, ``mri3d.frames``, ``mri3d.db``, ``mri3d.errors``.
"""
