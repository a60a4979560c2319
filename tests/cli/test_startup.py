"""The command line starts at once: a command imports only what it needs (issue 16).

Each command runs in a fresh interpreter, which then lists the heavy packages it has imported. Timing is
bench/cli_startup.py's job; this pins the cause of a slow start (OpenCV, FAISS, gtsam, matplotlib, scipy,
the HTTP stack imported by every command).
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

HEAVY = ("cv2", "faiss", "gtsam", "matplotlib", "scipy", "flask", "apiflask", "gunicorn", "shapely", "PIL")

PROBE = """
import json, sys
from mri3d.cli import main
try:
    main(sys.argv[1:], standalone_mode=False)
finally:
    heavy = sorted({m.split('.')[0] for m in sys.modules} & set(json.loads(HEAVY)))
    sys.stderr.write('\\nIMPORTED ' + json.dumps(heavy) + '\\n')
"""


def imported_by(*args: str, heavy=HEAVY) -> list[str]:
    code = PROBE.replace("json.loads(HEAVY)", repr(json.dumps(list(heavy))).join(("json.loads(", ")")))
    done = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=300)
    line = [x for x in done.stderr.splitlines() if x.startswith("IMPORTED ")]
    assert line, done.stderr
    return json.loads(line[-1][len("IMPORTED "):])


@pytest.mark.parametrize("args", [("--version",), ("--help",), ("pairs", "--help"), ("serve", "--help")])
def test_help_and_version_import_nothing_heavy(args):
    assert imported_by(*args) == []


def test_listing_pairs_imports_no_vision_no_adjustment_no_http(karlsruhe_db):
    assert imported_by("pairs", "--db", str(karlsruhe_db)) == []
    assert imported_by("images", "--db", str(karlsruhe_db), "--json") == []


def test_a_database_typo_is_reported_without_the_stack(tmp_path):
    """Not even numpy, pyproj or sqlite-utils: the missing file is said first."""
    for command in ("pairs", "images"):
        assert imported_by(command, "--db", str(tmp_path / "no-such.sqlite"),
                           heavy=(*HEAVY, "numpy", "pyproj", "sqlite_utils")) == []
