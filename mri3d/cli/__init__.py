"""The ``mri3d`` command line, the top floor: one module per command group, each a thin layer over the services.

``common`` holds the click group ``main`` and what every command shares; ``drives`` (ingest, listings, map),
``adjust`` (adjusting a drive), ``serve`` (the HTTP API), ``measure`` (measurement, check points, resection,
relative orientation, audits), ``relocalize`` (features, landmarks, relocalising a photo), ``terrain``
(terrain maps, rig design, chessboard calibration), ``tokens`` (API tokens) and ``poses`` (pose history,
restoring a pose) register
their commands on it when imported here. May import every other package
of mri3d; ``serve`` is the only module that imports the HTTP app (``mri3d.api``), as the composition root.
"""

from mri3d.cli import adjust, drives, measure, poses, relocalize, serve, terrain, tokens  # noqa: F401  (registers)
from mri3d.cli.common import main

__all__ = ["main"]
