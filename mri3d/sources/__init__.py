"""Readers of what a recording brings: KITTI raw calibration and OXTS packets, Karlsruhe and Middlebury
layouts, NMEA logs and CSV trajectory tables, EXIF of a photo. They turn files into numpy arrays and
plain descriptions; nothing here touches the database.

May import ``mri3d.pose``, ``mri3d.frames`` and ``mri3d.errors``.
"""
