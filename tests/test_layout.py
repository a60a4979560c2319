"""The house: one import root in the wheel, the arrows of DESIGN.md (import-linter), no import circles.

The package is installed once into a temporary folder (``pip install --no-deps --target``), because only
there do api/, db/ and adjustment/ sit inside mri3d/ as the wheel lays them out; import-linter and grimp
then read the installed tree, not the source folders.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

CYCLES = textwrap.dedent("""
    import json, sys
    import grimp
    graph = grimp.build_graph("mri3d")
    edges = {m: set(graph.find_modules_directly_imported_by(m)) & graph.modules for m in graph.modules}
    index, low, stack, on_stack, circles, counter = {}, {}, [], set(), [], [0]
    def strongconnect(v):  # Tarjan, iterative enough for a graph of ~130 modules
        index[v] = low[v] = counter[0]; counter[0] += 1; stack.append(v); on_stack.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                strongconnect(w); low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop(); on_stack.discard(w); comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or v in edges[v]:
                circles.append(sorted(comp))
    sys.setrecursionlimit(10000)
    for v in sorted(graph.modules):
        if v not in index:
            strongconnect(v)
    print(json.dumps({"modules": sorted(graph.modules), "circles": circles}))
""")


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """The project installed as a user's pip would lay it out (no dependencies), in a temporary folder."""
    target = tmp_path_factory.mktemp("wheel")
    out = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(target),
                          str(ROOT)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    return target


def run_in(target: Path, *args: str, **kw) -> subprocess.CompletedProcess:
    """Run a command with only the installed copy of mri3d importable (cwd and PYTHONPATH = ``target``)."""
    return subprocess.run(list(args), cwd=target, env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"},
                          capture_output=True, text=True, **kw)


def test_the_wheel_installs_one_import_root(installed):
    tops = sorted(p.name for p in installed.iterdir() if not p.name.endswith(".dist-info") and p.name != "bin")
    assert tops == ["mri3d"]
    for sub in ("api", "db", "adjustment", "cli", "frames", "measure", "relocalize", "terrain"):
        assert (installed / "mri3d" / sub / "__init__.py").is_file(), sub
    assert (installed / "mri3d" / "data" / "grids" / "egm96_15.gtx").is_file()  # package data came along
    assert (installed / "mri3d" / "data" / "vlad_k64.npy").is_file()


def test_every_package_says_what_it_does_and_may_import(installed):
    for init in sorted((installed / "mri3d").glob("*/__init__.py")):
        if init.parent.name == "data":
            continue
        text = init.read_text()
        assert text.startswith('"""') and len(text) > 120, f"{init.parent.name}/__init__.py has no docstring"
        assert "import" in text.lower(), f"{init.parent.name}/__init__.py does not say what it may import"


def test_top_of_mri3d_stays_small():
    tops = sorted(p.name for p in (ROOT / "mri3d").glob("*.py"))
    assert len(tops) <= 8, tops


def test_the_arrows_of_design_md_hold(installed):
    """pyproject.toml's import-linter contracts: layers cli -> api -> services -> frames -> {adjustment, db},
    the HTTP app never imports storage or adjustment, no sqlite outside db."""
    lint = Path(sys.executable).with_name("lint-imports")
    out = run_in(installed, str(lint), str(ROOT / "pyproject.toml"), "--no-cache")
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
    assert "BROKEN" not in out.stdout and out.stdout.count("KEPT") >= 5


def test_no_import_circles(installed):
    out = run_in(installed, sys.executable, "-c", CYCLES)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout)
    assert {"mri3d.api.app", "mri3d.db.store", "mri3d.adjustment.resection", "mri3d.cli.drives"} <= set(result["modules"])
    assert result["circles"] == []


def test_no_import_of_the_old_top_level_names():
    """``import api`` / ``from db.store import`` would work from a source checkout only; the wheel has no such names."""
    offenders = []
    for folder in ("mri3d", "api", "db", "adjustment", "tests", "bench"):
        for path in (ROOT / folder).rglob("*.py"):
            for n, line in enumerate(path.read_text().splitlines(), 1):
                s = line.strip()
                for name in ("api", "db", "adjustment"):
                    if s.startswith((f"import {name}.", f"import {name} ", f"from {name} import", f"from {name}.")) \
                            or s == f"import {name}":
                        offenders.append(f"{path.relative_to(ROOT)}:{n}: {s}")
    assert offenders == []
