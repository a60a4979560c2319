"""mri3d: a database of georeferenced stereo pairs whose images are measurable, with honest uncertainty.

One import root. Capability packages, each saying in its docstring what it may import; imports point
down this list only (``pyproject.toml``'s import-linter contracts hold it, see tests/test_layout.py):

    cli/          the command line (top floor; ``cli.serve`` alone imports the HTTP app)
    api/          the HTTP API (installed from the top-level folder api/)
    ingest/       storing a drive (imports relocalize/ for the per-image index)
    relocalize/   the images as a GPS
    quality/      resection, relative orientation, tie points, audits;   terrain/  3D terrain maps
    measure/      intersection services, accuracy tables
    catalog       read services;   vision/  rectification, SIFT, stereo matching;   sources/  readers
    pose/         cameras, rigs, trajectories, direct georeferencing
    frames/       geodesy, heights, rotations, time
    storage       the HTTP app's door to storage
    errors        the one exception tree
    adjustment/   least squares on numpy arrays (from adjustment/); imports nothing of mri3d
    db/           storage (from db/); imports nothing of mri3d
"""

import os
import sys

BLAS_THREADS_VARIABLE = "OPENBLAS_NUM_THREADS"
"""One thread per BLAS call, unless the user set this variable: mri3d parallelises across images, pairs and
requests itself, and OpenBLAS's own threads on top of that, spinning between calls, cost CPU and time on a
small machine: on 2 cores an ingest with features took 0.69 CPU-s a pair against 0.49, a relocalisation 0.31 s
and 0.49 CPU-s against 0.24 s and 0.36 (``python bench/blas_threads.py``). numpy's and scipy's OpenBLAS
read the variable when they load; those loaded before mri3d (numpy imported first) are limited with
threadpoolctl. FAISS's own OpenBLAS follows OpenMP and is left as it is (one FAISS thread made no
measurable difference)."""


def _one_blas_thread() -> None:
    if BLAS_THREADS_VARIABLE in os.environ:
        return
    os.environ[BLAS_THREADS_VARIABLE] = "1"
    if "numpy" in sys.modules or "scipy" in sys.modules:
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=1, user_api="blas")


_one_blas_thread()
