"""The measuring page in a real browser: `mri3d serve` as a subprocess on the bundled Karlsruhe sample (and on
fixtures/reloc_synthetic's rendered drive with exact truth, and on an adjusted copy of Karlsruhe), driven by
Debian's /usr/bin/chromium through Playwright for Python (its own browser download is never used).

Each page records every request it makes (all must go to the server's own origin; others are aborted and
reported) and every console error and uncaught exception (there must be none, bar the ones a test expects).
"""

from __future__ import annotations

import contextlib
import json
import re
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

import pytest
from conftest import copy_db

from .browser import CHROMIUM, CHROMIUM_ARGS, browser_missing

SERVER_START_S = 60
SYNTHETIC = Path(__file__).resolve().parents[2] / "fixtures" / "reloc_synthetic"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Server:
    base: str  # http://127.0.0.1:PORT
    db: Path

    def get(self, path: str):
        with urllib.request.urlopen(self.base + path, timeout=30) as r:
            return json.load(r)

    def get_bytes(self, path: str) -> bytes:
        with urllib.request.urlopen(self.base + path, timeout=30) as r:
            return r.read()

    def post(self, path: str, body: dict) -> tuple[int, dict]:
        req = urllib.request.Request(self.base + path, data=json.dumps(body).encode(), method="POST",
                                     headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=60) as r:
                return r.status, json.load(r)
        except urllib.error.HTTPError as err:
            return err.code, json.load(err)


@contextlib.contextmanager
def serving(db: Path, *options: str, health_headers: dict | None = None):
    """`mri3d serve` on ``db`` (with ``options``), on a free port; up once /api/v1/health answers (sent with
    ``health_headers``); stopped by its handle after."""
    port = free_port()
    mri3d = Path(sys.executable).with_name("mri3d")
    cmd = [str(mri3d)] if mri3d.exists() else [sys.executable, "-c", "from mri3d.cli import main; main()"]
    log = db.parent / "serve.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd + ["serve", "--db", str(db), "--host", "127.0.0.1", "--port", str(port), *options],
                                stdout=out, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + SERVER_START_S
        while True:
            if proc.poll() is not None:
                pytest.fail(f"mri3d serve exited with {proc.returncode}: {log.read_text()[-2000:]}")
            try:
                health = urllib.request.Request(f"{base}/api/v1/health", headers=health_headers or {})
                with urllib.request.urlopen(health, timeout=1) as r:
                    if json.load(r)["status"] == "ok":
                        break
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"mri3d serve did not answer /api/v1/health within {SERVER_START_S} s")
            time.sleep(0.1)  # polling the health check, not waiting for a fixed time
        yield Server(base, db)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="session")
def web_server(karlsruhe_db):
    """`mri3d serve` on the Karlsruhe database."""
    with serving(karlsruhe_db) as server:
        yield server


@pytest.fixture(scope="session")
def synthetic_drive(tmp_path_factory):
    """fixtures/reloc_synthetic's five rendered pairs stored with their exact poses: (database path, truth.json
    dict, the rendered scene (tests.synthetic.scene.Scene) for the exact point seen at any pixel)."""
    import numpy as np

    from mri3d.db.store import Store
    from mri3d.ingest.drive import ingest
    from mri3d.ingest.manifest import load_manifest
    from tests.synthetic import far_drive
    from tests.synthetic.make_reloc_fixture import SEED

    truth = json.loads((SYNTHETIC / "truth.json").read_text())
    tmp = tmp_path_factory.mktemp("synthetic")
    pairs = [(SYNTHETIC / p["left"], SYNTHETIC / p["right"], np.array(p["T_enu_from_left"])) for p in truth["pairs"]]
    manifest = tmp / "manifest.json"
    manifest.write_text(json.dumps(far_drive.manifest("synthetic-street", np.array(truth["K"]), truth["size_px"],
                                                      pairs)))
    db = tmp / "synthetic.sqlite"
    with Store(db) as store:
        assert ingest(store, load_manifest(manifest)).stored == len(pairs)
    assert truth["seed"] == SEED
    return db, truth, far_drive.street(SEED)


@pytest.fixture(scope="session")
def synthetic_server(synthetic_drive):
    with serving(synthetic_drive[0]) as server:
        yield server


@pytest.fixture(scope="session")
def adjusted_db(karlsruhe_db, tmp_path_factory):
    """A copy of the Karlsruhe database after `mri3d adjust` (a short window and few tracks, about 15 s): every
    camera's pose is 'adjusted' and the drive has an adjustment run."""
    from mri3d.adjust.service import adjust_stored_drive
    from mri3d.db.store import Store

    db = tmp_path_factory.mktemp("adjusted") / "adjusted.sqlite"
    copy_db(karlsruhe_db, db)  # a consistent copy even while the Karlsruhe server has the database open
    with Store(db) as store:
        report = adjust_stored_drive(store, "1", window=1, max_tracks=200)
    assert report["applied"] and report["refused"] is None, report.get("refused")
    return db


@pytest.fixture(scope="session")
def adjusted_server(adjusted_db):
    with serving(adjusted_db) as server:
        yield server


@pytest.fixture(scope="session")
def browser():
    reason = browser_missing()
    if reason:
        pytest.skip(reason)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
        yield b
        b.close()


@dataclass
class Tab:
    """A page with its record of foreign requests and console errors."""

    page: object
    base: str
    foreign: list = field(default_factory=list)
    errors: list = field(default_factory=list)
    allowed: list = field(default_factory=list)  # regexes of console errors a test expects

    def allow_console(self, pattern: str) -> None:
        self.allowed.append(re.compile(pattern))

    def unexpected_errors(self) -> list:
        return [e for e in self.errors if not any(p.search(e) for p in self.allowed)]

    def open(self, path: str = "/"):
        self.page.goto(self.base + path)
        self.page.wait_for_selector("body[data-ready=true]", timeout=30_000)
        return self.page


def make_tab(browser, server: Server, viewport: dict) -> tuple[object, Tab]:
    context = browser.new_context(viewport=viewport, device_scale_factor=1)
    page = context.new_page()
    tab = Tab(page, server.base)
    origin = urlsplit(server.base)[:2]

    def route(r):
        url = r.request.url
        if urlsplit(url)[:2] == origin:
            r.continue_()
        else:
            tab.foreign.append(url)
            r.abort()

    context.route("**/*", route)
    page.on("console", lambda m: tab.errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
    page.on("pageerror", lambda exc: tab.errors.append(f"page error: {exc}"))
    page.on("requestfailed", lambda req: None if req.url in tab.foreign else
            tab.errors.append(f"request failed: {req.url} {req.failure}"))
    return context, tab


def close_tab(context, tab: Tab) -> None:
    context.close()
    assert tab.foreign == [], f"requests to other origins: {tab.foreign}"
    assert tab.unexpected_errors() == [], tab.unexpected_errors()


@pytest.fixture
def tab(browser, web_server):
    """A 1280x800 page on the server; after the test: no foreign request, no console error."""
    context, t = make_tab(browser, web_server, {"width": 1280, "height": 800})
    yield t
    close_tab(context, t)


@pytest.fixture
def phone_tab(browser, web_server):
    context, t = make_tab(browser, web_server, {"width": 390, "height": 844})
    yield t
    close_tab(context, t)


@pytest.fixture
def synthetic_tab(browser, synthetic_server):
    context, t = make_tab(browser, synthetic_server, {"width": 1280, "height": 800})
    yield t
    close_tab(context, t)


@pytest.fixture
def adjusted_tab(browser, adjusted_server):
    context, t = make_tab(browser, adjusted_server, {"width": 1280, "height": 800})
    yield t
    close_tab(context, t)
