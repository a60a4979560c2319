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

BLAS_THREADS_VARIABLE = "OPENBLAS_NUM_THREADS"
"""One thread per BLAS call, unless the user set it: numpy's, scipy's and FAISS's OpenBLAS read this when they
load (importing mri3d before numpy sets it for all three). mri3d parallelises across images, pairs and requests
itself; OpenBLAS's threads on top of that, spinning between calls, cost about a quarter of an ingest's CPU and a
third of a relocalisation's on 2 cores (``python bench/blas_threads.py``)."""
os.environ.setdefault(BLAS_THREADS_VARIABLE, "1")
