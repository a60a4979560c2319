"""The storage seam holds: no SQL text, no database driver and no ``.db`` handle outside db/.

Every .py file under mri3d/ (the services), api/ and adjustment/ is parsed with ``ast``; the check fails,
naming file:line, on

- a string constant that starts (after whitespace) with an SQL statement keyword (SELECT, INSERT, UPDATE,
  DELETE, CREATE, PRAGMA, BEGIN; upper case, as SQL is written here) -- f-string parts included;
- an attribute access ``.db`` or ``._db`` on anything (``store.db`` was the sqlite-utils handle);
- an import of ``sqlite3`` or ``sqlite_utils`` (or anything inside them).

db/ is the one place allowed all three; a PostgreSQL backend replaces db/ and nothing else.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCANNED = ("mri3d", "api", "adjustment")
SQL_START = re.compile(r"\s*(SELECT|INSERT|UPDATE|DELETE|CREATE|PRAGMA|BEGIN)\b")
HANDLES = {"db", "_db"}
DRIVERS = {"sqlite3", "sqlite_utils"}


def violations_in(source: str, name: str) -> list[str]:
    """``name:line: reason`` for each breach of the seam in one file's source."""
    found = []
    for node in ast.walk(ast.parse(source, filename=name)):
        line = getattr(node, "lineno", 0)
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and SQL_START.match(node.value):
            found.append(f"{name}:{line}: SQL text {node.value.strip()[:40]!r}")
        elif isinstance(node, ast.Attribute) and node.attr in HANDLES:
            found.append(f"{name}:{line}: attribute access .{node.attr}")
        elif isinstance(node, ast.Import):
            found += [f"{name}:{line}: import {a.name}" for a in node.names if a.name.split(".")[0] in DRIVERS]
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in DRIVERS:
            found.append(f"{name}:{line}: from {node.module} import ...")
    return sorted(found, key=lambda f: int(f.split(":")[1]))


def violations(root: Path = ROOT, folders=SCANNED) -> list[str]:
    out = []
    for folder in folders:
        files = sorted((root / folder).rglob("*.py"))
        assert files, f"nothing to scan under {root / folder}"
        for path in files:
            out += violations_in(path.read_text(encoding="utf-8"), str(path.relative_to(root)))
    return out


def test_no_sql_driver_or_db_handle_outside_db():
    found = violations()
    assert not found, "the storage seam is breached (move these into db/):\n" + "\n".join(found)


def test_the_check_sees_each_kind_of_breach():
    """The scanner itself: each kind of breach is found, with its line; clean code passes."""
    bad = '''import sqlite3
from sqlite_utils import Database
import sqlite_utils.db
rows = store.db["pair"].count
conn = store._db
sql = """
    SELECT id FROM pair"""
x = f"INSERT INTO {table} VALUES (?)"
cur.execute("pragma x")  # lower case: not SQL as this project writes it
'''
    found = violations_in(bad, "bad.py")
    assert [f.split(": ", 1)[0] for f in found] == ["bad.py:1", "bad.py:2", "bad.py:3", "bad.py:4", "bad.py:5",
                                                     "bad.py:6", "bad.py:8"], found
    clean = '"""Select the pairs; update the map."""\nrows = store.pair_ids()\nname = "db_path"\ndb = 1\n'
    assert violations_in(clean, "clean.py") == []
