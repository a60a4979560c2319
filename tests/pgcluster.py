"""A throwaway PostgreSQL/PostGIS cluster for tests and benchmarks.

``start_postgres(base_dir)`` runs Debian's ``initdb`` as the ``postgres`` user (when we are root) in a private
``/tmp/mri3d-pg-*`` folder, starts the server on a free port on 127.0.0.1 with its unix socket there, fsync
off (a test cluster: speed over durability), waits on ``pg_isready`` with a deadline and returns
``(url, stop)``: ``url`` is ``postgresql://postgres@127.0.0.1:PORT/postgres`` (trust authentication on the
loopback only) and ``stop()`` kills the server (``pg_ctl stop -m immediate``), copies its log to
``base_dir/postgres.log`` and removes the cluster's folder.

When the binaries or the PostGIS extension are missing (a fresh clone without ``.ci/run``'s packages),
``start_postgres`` calls ``pytest.skip`` with the reason; ``missing()`` returns that reason (or None) for
callers outside pytest, e.g. ``bench/``.
"""

from __future__ import annotations

import atexit
import contextlib
import glob
import os
import shutil
import socket
import subprocess
import tempfile
import time
from pathlib import Path

POSTGIS_CONTROL = "/usr/share/postgresql/{major}/extension/postgis.control"
READY_TIMEOUT_S = 60.0


def _bin_dir() -> Path | None:
    """The newest /usr/lib/postgresql/<major>/bin holding initdb, or None."""
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(Path(p).parts[4]))
    return Path(found[-1]).parent if found else None


def missing() -> str | None:
    """Why no test cluster can be started here (None when it can)."""
    bin_dir = _bin_dir()
    if bin_dir is None:
        return "PostgreSQL not installed (no /usr/lib/postgresql/*/bin/initdb; .ci/run installs postgresql-15-postgis-3)"
    major = bin_dir.parent.name
    if not Path(POSTGIS_CONTROL.format(major=major)).exists():
        return f"PostGIS not installed for PostgreSQL {major} (apt-get install postgresql-{major}-postgis-3)"
    if os.geteuid() == 0:
        try:
            import pwd

            pwd.getpwnam("postgres")
        except KeyError:
            return "running as root without a 'postgres' user to run initdb as"
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _as_postgres(cmd: list[str]) -> list[str]:
    """``cmd`` run as the postgres user when we are root (initdb refuses to run as root)."""
    return ["runuser", "-u", "postgres", "--", *cmd] if os.geteuid() == 0 else cmd


def _chown_postgres(path: Path) -> None:
    if os.geteuid() == 0:
        shutil.chown(path, "postgres", "postgres")


def _wait_ready(bin_dir: Path, port: int, log: Path, deadline_s: float = READY_TIMEOUT_S) -> None:
    """Poll ``pg_isready`` until the server accepts connections; RuntimeError with the log at the deadline."""
    deadline = time.monotonic() + deadline_s
    while time.monotonic() < deadline:
        ok = subprocess.run(
            [str(bin_dir / "pg_isready"), "-h", "127.0.0.1", "-p", str(port), "-U", "postgres", "-q"], check=False
        ).returncode == 0
        if ok:
            return
        time.sleep(0.1)
    text = log.read_text(errors="replace") if log.exists() else "(no log)"
    raise RuntimeError(f"PostgreSQL did not become ready on port {port} within {deadline_s:.0f} s:\n{text}")


def start_postgres(base_dir: Path) -> tuple[str, callable]:
    """Start a cluster under ``base_dir`` (created if needed); returns ``(url, stop)``.

    Skips the calling test (``pytest.skip``) when PostgreSQL or PostGIS is not installed."""
    reason = missing()
    if reason:
        import pytest

        pytest.skip(reason)
    bin_dir = _bin_dir()
    base_dir = Path(base_dir).resolve()
    base_dir.mkdir(parents=True, exist_ok=True)
    # The cluster itself lives in a private folder under /tmp, not in base_dir: pytest resets its own tmp root to
    # mode 0700 whenever a session starts (other pytest runs too), which would lock the postgres user out.
    home = Path(tempfile.mkdtemp(prefix="mri3d-pg-"))
    os.chmod(home, 0o755)
    data, log = home / "pgdata", home / "postgres.log"
    data.mkdir()
    _chown_postgres(data)
    log.touch()
    _chown_postgres(log)
    _chown_postgres(home)
    subprocess.run(
        _as_postgres([str(bin_dir / "initdb"), "-D", str(data), "-U", "postgres", "-A", "trust", "-E", "UTF8",
                      "--no-sync", "--locale=C"]),
        check=True, capture_output=True,
    )
    port = _free_port()
    options = (f"-c listen_addresses=127.0.0.1 -c port={port} -c unix_socket_directories={home} "
               "-c fsync=off -c synchronous_commit=off -c full_page_writes=off -c max_connections=200")
    subprocess.run(
        _as_postgres([str(bin_dir / "pg_ctl"), "-D", str(data), "-l", str(log), "-o", options, "-w", "-t", "60",
                      "start"]),
        check=True, capture_output=True,
    )
    _wait_ready(bin_dir, port, log)

    stopped = []

    def stop() -> None:
        if stopped:
            return
        stopped.append(True)
        subprocess.run(_as_postgres([str(bin_dir / "pg_ctl"), "-D", str(data), "stop", "-m", "immediate"]),
                       check=False, capture_output=True)
        with contextlib.suppress(OSError):  # the server's log outlives the cluster, for a failed test's post-mortem
            shutil.copy(log, base_dir / "postgres.log")
        shutil.rmtree(home, ignore_errors=True)

    atexit.register(stop)  # also when the caller never gets to call it (an interrupted test session)
    return f"postgresql://postgres@127.0.0.1:{port}/postgres", stop


def create_database(url: str, name: str, template: str | None = None) -> str:
    """Create database ``name`` on the cluster of ``url`` (dropping one of that name first); its URL."""
    import psycopg

    with psycopg.connect(url, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        conn.execute(f'CREATE DATABASE "{name}"' + (f' TEMPLATE "{template}"' if template else ""))
    return url.rsplit("/", 1)[0] + "/" + name


def drop_database(url: str, name: str) -> None:
    """Drop database ``name`` on the cluster of ``url`` (closing its sessions)."""
    import psycopg

    with psycopg.connect(url, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


# mri3d's tables in an order that satisfies their foreign keys
TABLES = ("project", "rig", "camera", "drive", "trajectory_sample", "blob", "image", "pose", "pair", "ingest_run",
          "terrain_map", "feature", "landmark", "retrieval", "adjustment_run", "token")


def copy_sqlite_to_postgres(sqlite_path: Path, url: str) -> dict[str, int]:
    """Copy every row of an mri3d SQLite file into an mri3d PostgreSQL database whose schema is migrated and
    empty (open a ``PostgresStore`` on it first): ids kept, identity sequences moved past them, ``image.geom``
    set from lat/lon. Much faster than ingesting again (no SIFT); the image files are not copied (point
    ``--images-dir`` at ``<file>.images``). Returns the rows copied by table."""
    import sqlite3

    import psycopg

    src = sqlite3.connect(sqlite_path)
    copied = {}
    try:
        have = {r[0] for r in src.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        with psycopg.connect(url) as conn:
            for table in (t for t in TABLES if t in have):
                cur = src.execute(f"SELECT * FROM {table}")
                cols = ", ".join(f'"{d[0]}"' for d in cur.description)
                n = 0
                with conn.cursor().copy(f"COPY {table} ({cols}) FROM STDIN") as copy:
                    for row in cur:
                        copy.write_row(row)
                        n += 1
                copied[table] = n
                if n and table not in ("blob", "feature", "landmark", "retrieval"):
                    conn.execute(f"SELECT setval(pg_get_serial_sequence('{table}', 'id'), (SELECT max(id) FROM {table}))")
            conn.execute("UPDATE image SET geom = ST_SetSRID(ST_MakePoint(lon_deg, lat_deg), 4326) "
                         "WHERE lat_deg IS NOT NULL")
    finally:
        src.close()
    return copied


if __name__ == "__main__":  # manual check: start, print the URL, stop
    import tempfile

    url, stop_fn = start_postgres(Path(tempfile.mkdtemp()) / "pg")
    print(url)
    stop_fn()
