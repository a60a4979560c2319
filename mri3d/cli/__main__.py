"""``python -m mri3d.cli``: the same as the ``mri3d`` command."""

from mri3d.cli import main

main()
