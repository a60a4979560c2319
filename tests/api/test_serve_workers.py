"""``mri3d serve`` as a user runs it: gunicorn workers, an access log, one-line start-up errors, and links that a
client's Host header cannot redirect.

The server is started by the module fixture on a free port on 127.0.0.1 (``--workers 2``), polled until
``/health`` answers (deadline), and stopped with SIGTERM at the end. Which worker answered is the
``X-Mri3d-Worker`` header (its pid); the oracle for "two workers" is two distinct pids, both children of
the server process.
"""

from __future__ import annotations

import http.client
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import copy_db

from mri3d.api.app import create_app

MRI3D = str(Path(sys.executable).with_name("mri3d"))
DEADLINE_S = 90.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def get(port: int, path: str, headers: dict | None = None) -> tuple[int, dict, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
    try:
        conn.request("GET", path, headers={"Connection": "close", **(headers or {})})
        resp = conn.getresponse()
        return resp.status, dict(resp.getheaders()), resp.read()
    finally:
        conn.close()


def wait_for(condition, what: str, deadline_s: float = DEADLINE_S):
    deadline = time.monotonic() + deadline_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.05)


def start_serve(args: list[str], port: int, log: Path) -> subprocess.Popen:
    """``mri3d serve ARGS --port PORT`` with its output in ``log``, once /health answers (deadline, not a clock)."""
    with open(log, "wb") as out:
        proc = subprocess.Popen([MRI3D, "serve", *args, "--port", str(port)], stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)

    def up():
        if proc.poll() is not None:
            pytest.fail(f"mri3d serve exited: {log.read_text()[-3000:]}")
        try:
            return get(port, "/api/v1/health")[0] == 200
        except OSError:
            return False

    wait_for(up, "the server to answer /health")
    return proc


def stop_serve(proc: subprocess.Popen) -> None:
    """SIGTERM, then the server must stop within 60 s (else it is killed and the test fails)."""
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        pytest.fail("mri3d serve did not stop within 60 s of SIGTERM")


@pytest.fixture(scope="module")
def server(karlsruhe_db, tmp_path_factory):
    work = tmp_path_factory.mktemp("serve")
    db = copy_db(karlsruhe_db, work / "k.sqlite")
    port = free_port()
    log = work / "serve.log"
    proc = start_serve(["--db", str(db), "--workers", "2", "--threads", "2", "--heavy-processes", "0"], port, log)
    yield {"port": port, "proc": proc, "log": log, "db": db}
    stop_serve(proc)


def children_of(pid: int) -> set[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return {int(p) for p in out.split()}


def test_two_worker_processes_answer(server):
    port, seen = server["port"], set()
    lock = threading.Lock()

    def hammer():
        for _ in range(20):
            status, headers, _ = get(port, "/api/v1/health")
            assert status == 200
            with lock:
                seen.add(int(headers["X-Mri3d-Worker"]))

    def two_pids():
        threads = [threading.Thread(target=hammer) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return len(seen) >= 2

    wait_for(two_pids, "answers from two worker processes")
    assert len(seen) == 2 and seen <= children_of(server["proc"].pid)   # the workers, not the master
    assert server["proc"].pid not in seen


def test_kept_alive_connections_opened_together_spread_over_both_workers(server):
    """16 connections opened at once, each kept alive for 5 requests: both workers answer some of them. Each worker
    listens on its own SO_REUSEPORT socket, so the kernel hashes each connection to one of the two: all 16 on one
    worker has probability 2 / 2^16. (On one shared socket the workers race to accept, and about half of the runs
    put all 8 connections of bench/measure.py's wrk clients on one worker.)"""
    conns = [http.client.HTTPConnection("127.0.0.1", server["port"], timeout=DEADLINE_S) for _ in range(16)]
    for conn in conns:
        conn.connect()
    owner = {}
    for _ in range(5):
        for k, conn in enumerate(conns):
            conn.request("GET", "/api/v1/health")
            response = conn.getresponse()
            response.read()
            assert response.status == 200
            assert owner.setdefault(k, response.getheader("X-Mri3d-Worker")) == response.getheader("X-Mri3d-Worker")
    for conn in conns:
        conn.close()
    assert len(set(owner.values())) == 2


def test_every_request_has_an_access_log_line(server):
    marker = f"/api/v1/pairs/{10**9 + time.time_ns() % 10**9}"  # a path no other request has: an unknown pair
    for _ in range(3):
        assert get(server["port"], marker)[0] == 404
    pattern = re.compile(r'"GET ' + re.escape(marker) + r' HTTP/1\.1" 404 \d+ \d+ms <?\d+>?')
    wait_for(lambda: len(pattern.findall(server["log"].read_text())) == 3, "three access-log lines")


def test_a_forged_host_header_does_not_reach_the_next_link(server):
    port = server["port"]
    status, _, body = get(port, "/api/v1/pairs?limit=2", {"Host": "evil.example", "X-Forwarded-Host": "evil.example",
                                                            "X-Forwarded-Proto": "https"})
    import json

    nxt = json.loads(body)["next"]
    assert status == 200 and nxt.startswith(f"http://127.0.0.1:{port}/api/v1/pairs?") and "evil" not in nxt


def test_a_port_in_use_and_a_port_out_of_range_are_one_line_errors(server):
    busy = subprocess.run([MRI3D, "serve", "--db", str(server["db"]), "--port", str(server["port"])],
                          capture_output=True, text=True, timeout=120)
    assert busy.returncode == 2 and busy.stdout == ""
    assert busy.stderr.strip().count("\n") == 0 and "already in use" in busy.stderr and str(server["port"]) in busy.stderr
    out_of_range = subprocess.run([MRI3D, "serve", "--port", "99999"], capture_output=True, text=True, timeout=120)
    assert out_of_range.returncode == 2 and out_of_range.stderr.strip() == \
        "mri3d: error: port: 99999 is not a TCP port (1-65535)"
    bad_url = subprocess.run([MRI3D, "serve", "--db", str(server["db"]), "--port", str(free_port()),
                              "--public-url", "ftp://x/y"], capture_output=True, text=True, timeout=120)
    assert bad_url.returncode == 2 and "public_url" in bad_url.stderr and bad_url.stderr.strip().count("\n") == 0


# ---- the app's link and proxy settings (no server needed) ---------------------------------------------


def next_link(app, headers: dict, remote_addr: str = "127.0.0.1") -> str:
    client = app.test_client()
    resp = client.get("/api/v1/pairs?limit=2", headers=headers, environ_base={"REMOTE_ADDR": remote_addr})
    assert resp.status_code == 200
    return resp.get_json()["next"]


def test_public_url_builds_next_whatever_the_host(karlsruhe_db):
    app = create_app({"DB_PATH": str(karlsruhe_db), "TESTING": True, "PUBLIC_URL": "https://mri3d.example.org"})
    assert next_link(app, {"Host": "evil.example"}).startswith("https://mri3d.example.org/api/v1/pairs?")
    relative = create_app({"DB_PATH": str(karlsruhe_db), "TESTING": True, "PUBLIC_URL": ""})
    assert next_link(relative, {"Host": "evil.example"}).startswith("/api/v1/pairs?")


def test_forwarded_headers_count_only_from_the_trusted_proxy(karlsruhe_db):
    app = create_app({"DB_PATH": str(karlsruhe_db), "TESTING": True, "PUBLIC_URL": "", "PROXY_HOPS": 1,
                      "FORWARDED_ALLOW_IPS": "10.0.0.1"})
    forwarded = {"X-Forwarded-Prefix": "/mri3d", "X-Forwarded-For": "203.0.113.7"}
    assert next_link(app, forwarded, "10.0.0.1").startswith("/mri3d/api/v1/pairs?")   # the proxy's prefix
    assert next_link(app, forwarded, "10.0.0.2").startswith("/api/v1/pairs?")          # anyone else: ignored
    untrusting = create_app({"DB_PATH": str(karlsruhe_db), "TESTING": True, "PUBLIC_URL": ""})
    assert next_link(untrusting, forwarded, "10.0.0.1").startswith("/api/v1/pairs?")   # 0 hops: no one


def test_trusted_proxies_may_be_networks_and_ipv4_mapped_peers_count_as_ipv4(karlsruhe_db):
    app = create_app({"DB_PATH": str(karlsruhe_db), "TESTING": True, "PUBLIC_URL": "", "PROXY_HOPS": 1,
                      "FORWARDED_ALLOW_IPS": "10.0.0.0/8,127.0.0.1"})
    forwarded = {"X-Forwarded-Prefix": "/mri3d"}
    assert next_link(app, forwarded, "10.200.3.4").startswith("/mri3d/api/v1/pairs?")
    assert next_link(app, forwarded, "::ffff:127.0.0.1").startswith("/mri3d/api/v1/pairs?")
    assert next_link(app, forwarded, "11.0.0.1").startswith("/api/v1/pairs?")
    assert next_link(app, forwarded, "not-an-address").startswith("/api/v1/pairs?")
    bad = subprocess.run([MRI3D, "serve", "--db", str(karlsruhe_db), "--port", str(free_port()),
                          "--forwarded-allow-ips", "10.0.0.0/33"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stderr.startswith("mri3d: error: forwarded_allow_ips:")
    assert bad.stderr.strip().count("\n") == 0


def test_serving_every_interface_without_a_token_warns_loudly(karlsruhe_db, tmp_path):
    db = copy_db(karlsruhe_db, tmp_path / "open.sqlite")
    log = tmp_path / "serve.log"
    proc = start_serve(["--db", str(db), "--host", "0.0.0.0", "--heavy-processes", "0", "--no-access-log"],
                       free_port(), log)
    try:
        warning = [line for line in log.read_text().splitlines() if "WARNING" in line]
        assert len(warning) == 1 and "0.0.0.0" in warning[0] and "mri3d token create" in warning[0]
    finally:
        stop_serve(proc)
