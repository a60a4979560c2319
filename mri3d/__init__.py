"""mri3d: a database of georeferenced stereo pairs whose images are measurable, with honest uncertainty.

One import root. Capability packages, each saying in its docstring what it may import:

    cli/         the command line (top floor; ``serve`` alone imports the HTTP app)
    api/         the HTTP API (installed from the top-level folder api/)
    ingest/      storing a drive            relocalize/  the images as a GPS
    quality/     resection, relative orientation, audits     terrain/  3D terrain maps
    measure/     intersection services, accuracy tables
    vision/      rectification, SIFT, stereo matching        sources/  readers of recordings
    pose/        cameras, rigs, trajectories, direct georeferencing
    frames/      geodesy, heights, rotations, time
    catalog, storage, errors    read services, the door to storage, the one exception tree
    adjustment/  least squares on numpy arrays (from adjustment/); imports nothing of mri3d
    db/          storage (from db/); imports nothing of mri3d

Arrows point down this list only; ``pyproject.toml``'s import-linter contract holds them.
"""
