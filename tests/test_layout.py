"""The house: one import root in the wheel, the arrows of DESIGN.md (import-linter), no import circles.

The package is installed once into a temporary folder (``pip install --no-deps --target``), because only
there do api/, db/ and adjustment/ sit inside mri3d/ as the wheel lays them out; import-linter and grimp
then read the installed tree, not the source folders.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import textwrap
import tomllib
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


PACKAGE_IMPORTS = textwrap.dedent("""
    import json
    import grimp
    graph = grimp.build_graph("mri3d")
    def owner(module):  # mri3d.X for mri3d.X.y
        return ".".join(module.split(".")[:2])
    out = {}
    for m in graph.modules:
        if m.count(".") >= 1:
            pkg = owner(m)
            out.setdefault(pkg, set()).update(owner(i) for i in graph.find_modules_directly_imported_by(m)
                                              if i.startswith("mri3d.") and owner(i) != pkg)
    print(json.dumps({k: sorted(v) for k, v in out.items()}))
""")


def declared_imports(docstring: str) -> set[str] | None:
    """What a package docstring says its package may import (``mri3d.X`` names), or None for "everything"."""
    if re.search(r"imports\s+nothing\s+of\s+(the\s+rest\s+of\s+)?mri3d", docstring, re.I):
        return set()
    found = re.search(r"(May import|imports only)(.*?)(never|\.\s|\.$)", docstring, re.S)
    if found is None or "every other package" in found.group(2):
        return None
    return set(re.findall(r"``(mri3d\.\w+)``", found.group(2)))


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """The project installed as a user's pip would lay it out (no dependencies), in a temporary folder."""
    source, target = tmp_path_factory.mktemp("source"), tmp_path_factory.mktemp("wheel")
    for name in ("pyproject.toml", "README.md"):  # a clean copy: setuptools' build/ folder stays out of the tree
        shutil.copy2(ROOT / name, source / name)
    for name in ("mri3d", "api", "db", "adjustment"):
        shutil.copytree(ROOT / name, source / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    out = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(target),
                          str(source)], capture_output=True, text=True)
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


def test_each_package_imports_only_what_its_docstring_allows(installed):
    out = run_in(installed, sys.executable, "-c", PACKAGE_IMPORTS)
    assert out.returncode == 0, out.stderr[-3000:]
    actual = json.loads(out.stdout)
    checked = []
    for init in sorted((installed / "mri3d").glob("*/__init__.py")):
        pkg = f"mri3d.{init.parent.name}"
        allowed = declared_imports(init.read_text())
        if allowed is None:
            continue
        checked.append(pkg)
        assert set(actual.get(pkg, ())) <= allowed, f"{pkg} imports {sorted(set(actual[pkg]) - allowed)} " \
                                                    f"that its docstring does not allow"
    assert len(checked) >= 12  # every package but cli states a list


def test_declared_imports_reads_the_docstrings_forms():
    assert declared_imports("Foo. May import ``mri3d.frames`` and ``mri3d.errors``.") == {"mri3d.frames", "mri3d.errors"}
    assert declared_imports("x: imports only ``mri3d.errors``.") == {"mri3d.errors"}
    assert declared_imports("Imports nothing of the rest of mri3d.") == set()
    assert declared_imports("May import ``mri3d.a``; never ``mri3d.db``") == {"mri3d.a"}
    assert declared_imports("May import every other package of mri3d.") is None


def test_the_circle_finder_finds_a_planted_circle(tmp_path):
    pkg = tmp_path / "mri3d"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("import mri3d.b\n")
    (pkg / "b.py").write_text("from mri3d import a\n")
    (pkg / "c.py").write_text("import mri3d.a\n")
    out = run_in(tmp_path, sys.executable, "-c", CYCLES)
    assert out.returncode == 0, out.stderr[-3000:]
    assert json.loads(out.stdout)["circles"] == [["mri3d.a", "mri3d.b"]]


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


def test_the_contracts_name_every_package(installed):
    """A new package must not slip past the contracts: the layers hold every package and top module of mri3d,
    and each forbidden contract lists every one that is not exempt by design."""
    children = {f"mri3d.{p.parent.name}" for p in (installed / "mri3d").glob("*/__init__.py")}
    children |= {f"mri3d.{p.stem}" for p in (installed / "mri3d").glob("*.py") if p.stem != "__init__"}
    cli = {f"mri3d.cli.{p.stem}" for p in (installed / "mri3d" / "cli").glob("*.py")} - {"mri3d.cli.__init__",
                                                                                       "mri3d.cli.__main__"}
    contracts = {c["name"]: c for c in tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
                 ["contracts"]}
    layered = {m.strip() for c in contracts.values() if c["type"] == "layers" for layer in c["layers"]
               for m in layer.split("|")}
    assert layered == children
    exempt = {"SQL only in db": {"mri3d.db"},
              "Storage is reached through the Store (mri3d.db.store) alone, never its SQL modules": {"mri3d.db"}}
    for name, allowed_out in exempt.items():
        assert set(contracts[name]["source_modules"]) | allowed_out == children, name
    serve = contracts["Only mri3d serve (the composition root) imports the HTTP app"]
    assert set(serve["source_modules"]) | {"mri3d.api", "mri3d.cli", "mri3d.cli.serve"} == children | cli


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
