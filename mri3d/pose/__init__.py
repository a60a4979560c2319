"""Where each camera is: cameras and rigs (intrinsics, distortion, mounting), GNSS/INS trajectories with
their quality gates, and direct georeferencing (camera pose from IMU pose, lever arm and boresight).

May import ``mri3d.frames`` and ``mri3d.errors``.
"""
