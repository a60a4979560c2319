"""What bench/measure.py's HTTP section and bench/load.py share: a server started as a user starts it, its
databases (the demo SQLite file, a throwaway PostgreSQL cluster), keep-alive clients, wrk, percentiles.

The server is ``mri3d serve --workers N`` on a free port on 127.0.0.1 (a subprocess, stopped with SIGTERM at
the end); ``/health`` is polled with a deadline until it answers. Latencies are wall-clock seconds on the
client side (``time.perf_counter``) around one request on a kept-alive connection.
"""

from __future__ import annotations

import http.client
import json
import os
import platform
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MRI3D = str(Path(sys.executable).with_name("mri3d"))
MANIFEST = ROOT / "fixtures" / "karlsruhe" / "manifest.json"
START_TIMEOUT_S = 120.0


def provenance() -> dict:
    """Date (UTC), commit, machine and load average of this run."""
    try:
        commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True,
                                check=False).stdout.strip()
        dirty = bool(subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain"], capture_output=True,
                                    text=True, check=False).stdout.strip())
    except OSError:
        commit, dirty = None, None
    return {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "commit": commit,
            "working_tree_modified": dirty,
            "machine": {"cpu_count": os.cpu_count(), "python": platform.python_version(),
                        "platform": platform.platform(), "processor": platform.processor()},
            "load_average_1_5_15": list(os.getloadavg())}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---- databases ----------------------------------------------------------------------------


def ingest_demo(db: str, images_dir: str | None = None) -> None:
    """``mri3d ingest manifest fixtures/karlsruhe/manifest.json --db DB [--images-dir DIR]``."""
    cmd = [MRI3D, "ingest", "manifest", str(MANIFEST), "--db", db]
    if images_dir:
        cmd += ["--images-dir", images_dir]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


@contextmanager
def backend(name: str, work: Path):
    """(db, images_dir or None) of the demo data on ``sqlite`` or ``postgresql``; skipped (None) when the
    PostgreSQL binaries are missing."""
    if name == "sqlite":
        db = str(work / "demo.sqlite")
        ingest_demo(db)
        yield db, None
        return
    sys.path.insert(0, str(ROOT / "tests"))
    import pgcluster

    reason = pgcluster.missing()
    if reason:
        print(f"[bench] PostgreSQL skipped: {reason}", file=sys.stderr)
        yield None, reason
        return
    url, stop = pgcluster.start_postgres(work / "pg")
    try:
        images = str(work / "pg-images")
        ingest_demo(url, images)
        yield url, images
    finally:
        stop()


# ---- the server ---------------------------------------------------------------------------


class Server:
    """``mri3d serve --workers N`` in a subprocess on a free port; ``stop()`` sends SIGTERM and waits."""

    def __init__(self, db: str, images_dir: str | None, workers: int = 2, threads: int = 4, extra=(),
                 log: Path | None = None):
        self.port = free_port()
        cmd = [MRI3D, "serve", "--db", db, "--port", str(self.port), "--workers", str(workers),
               "--threads", str(threads), *extra]
        if images_dir:
            cmd += ["--images-dir", images_dir]
        self.log = log or Path(tempfile.mkstemp(prefix="mri3d-serve-", suffix=".log")[1])
        self._fh = open(self.log, "wb")
        self.process = subprocess.Popen(cmd, stdout=self._fh, stderr=subprocess.STDOUT, start_new_session=True)
        self._wait_ready()

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"mri3d serve exited: {self.log.read_text()[-2000:]}")
            try:
                status, _, _ = request(self.connect(), "GET", "/api/v1/health")
                if status == 200:
                    return
            except OSError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"mri3d serve did not answer in {START_TIMEOUT_S} s")

    def connect(self) -> http.client.HTTPConnection:
        return http.client.HTTPConnection("127.0.0.1", self.port, timeout=300)

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait()
        self._fh.close()


def request(conn: http.client.HTTPConnection, method: str, path: str, body: bytes | None = None,
            headers: dict | None = None) -> tuple[int, bytes, dict]:
    """One request on ``conn`` (kept alive): (status, body, headers)."""
    h = {"Content-Type": "application/json"} if body is not None else {}
    h.update(headers or {})
    conn.request(method, path, body=body, headers=h)
    resp = conn.getresponse()
    data = resp.read()
    return resp.status, data, dict(resp.getheaders())


def percentiles_ms(seconds) -> dict:
    a = np.asarray(seconds, dtype=float) * 1e3
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max())}


# ---- clients ------------------------------------------------------------------------------


def sequential(server: Server, calls: list[tuple[str, str, bytes | None]]) -> tuple[list[float], list[int]]:
    """One client, one kept-alive connection: the latency (s) and status of each call in turn."""
    conn = server.connect()
    times, statuses = [], []
    for method, path, body in calls:
        t0 = time.perf_counter()
        status, _, _ = request(conn, method, path, body)
        times.append(time.perf_counter() - t0)
        statuses.append(status)
    conn.close()
    return times, statuses


def run_clients(server: Server, clients: int, duration_s: float, next_request,
                workers_seen: dict | None = None) -> tuple[float, dict, dict]:
    """``clients`` threads, each with its own kept-alive connection, sending ``next_request(k)()`` -> (name,
    method, path, body, headers) until ``duration_s`` has passed (``next_request(k)`` makes client k's source).
    Returns (elapsed s, {name: [latency s]}, {name: {status: count}}); a connection error counts as the status
    "connection error" and the client reconnects. ``workers_seen``, if given, is filled with {client k: {worker
    pid (the X-Mri3d-Worker header): answers}}: which worker each kept-alive connection landed on."""
    stop_at = time.perf_counter() + duration_s
    lock = threading.Lock()
    times: dict[str, list[float]] = {}
    statuses: dict[str, dict[str, int]] = {}

    def client(k: int) -> None:
        draw = next_request(k)
        conn = server.connect()
        mine: dict[str, list[float]] = {}
        seen: dict[str, dict[str, int]] = {}
        answered_by: dict[str, int] = {}
        while time.perf_counter() < stop_at:
            name, method, path, body, headers = draw()
            t0 = time.perf_counter()
            try:
                status, _, response_headers = request(conn, method, path, body, headers)
                worker = response_headers.get("X-Mri3d-Worker", "?")
                answered_by[worker] = answered_by.get(worker, 0) + 1
            except OSError:
                status = "connection error"
                conn.close()
                conn = server.connect()
            mine.setdefault(name, []).append(time.perf_counter() - t0)
            counts = seen.setdefault(name, {})
            counts[str(status)] = counts.get(str(status), 0) + 1
        conn.close()
        with lock:
            if workers_seen is not None:
                workers_seen[k] = answered_by
            for name, t in mine.items():
                times.setdefault(name, []).extend(t)
            for name, counts in seen.items():
                total = statuses.setdefault(name, {})
                for status, n in counts.items():
                    total[status] = total.get(status, 0) + n

    t0 = time.perf_counter()
    threads = [threading.Thread(target=client, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return time.perf_counter() - t0, times, statuses


def warm_up(server: Server, calls: list[tuple[str, str, bytes | None]], workers: int,
            max_tries: int = 200) -> dict[str, int]:
    """Send every distinct request target (each pair of ``calls``, by its body's ``pair_id``) until each of the
    ``workers`` processes (``X-Mri3d-Worker``) has answered it once, on fresh connections (the kernel hands them
    to the workers in turn), so that the timed runs after it find every worker's caches filled. Returns
    {target: tries}; a target no worker combination reached in ``max_tries`` is reported, not fatal."""
    firsts: dict[str, tuple[str, str, bytes | None]] = {}
    for method, path, body in calls:
        key = path + ("" if body is None else str(json.loads(body).get("pair_id", "")))
        firsts.setdefault(key, (method, path, body))
    tries: dict[str, int] = {}
    for key, (method, path, body) in firsts.items():
        seen: set[str] = set()
        n = 0
        while len(seen) < workers and n < max_tries:
            conn = server.connect()
            seen.add(request(conn, method, path, body)[2].get("X-Mri3d-Worker", ""))
            conn.close()
            n += 1
        tries[key] = n
    return tries


def python_throughput(server: Server, calls: list[tuple[str, str, bytes | None]], clients: int,
                      duration_s: float) -> dict:
    """``clients`` threads, each with a kept-alive connection, cycling through ``calls`` for ``duration_s``."""
    def cycle(k: int):
        position = iter(range(k, 1 << 62))
        return lambda: ("calls", *calls[next(position) % len(calls)], {})

    elapsed, times, statuses = run_clients(server, clients, duration_s, cycle)
    latencies = times.get("calls", [])
    return {"tool": "python http.client keep-alive threads", "clients": clients, "duration_s": elapsed,
            "requests": len(latencies), "requests_per_s": len(latencies) / elapsed,
            "statuses": statuses.get("calls", {}), "latency_ms": percentiles_ms(latencies)}


WRK_SCRIPT = """
local calls = {%s}
local i = 0
init = function(args) i = math.random(#calls) end
request = function()
  i = i %% #calls + 1
  local c = calls[i]
  if c[2] then
    return wrk.format(c[1], c[3], {["Content-Type"] = "application/json"}, c[2])
  end
  return wrk.format(c[1], c[3])
end
done = function(summary, latency, requests)
  io.write(string.format("MRI3D %%d %%d %%d %%d %%f %%f %%f %%f\\n", summary.requests, summary.duration,
    summary.errors.status, summary.errors.connect + summary.errors.read + summary.errors.write + summary.errors.timeout,
    latency:percentile(50), latency:percentile(90), latency:percentile(99), latency.max))
end
"""


def _lua_string(text: str) -> str:
    return "[==[" + text + "]==]"


def wrk_throughput(server: Server, calls: list[tuple[str, str, bytes | None]], clients: int,
                   duration_s: float, threads: int = 1) -> dict | None:
    """wrk (Debian's package) with ``clients`` connections cycling through ``calls``; None without wrk."""
    wrk = shutil.which("wrk")
    if wrk is None:
        return None
    entries = ", ".join("{%s, %s, %s}" % (_lua_string(m), _lua_string(b.decode()) if b is not None else "nil",
                                            _lua_string(p)) for m, p, b in calls)
    with tempfile.NamedTemporaryFile("w", suffix=".lua", delete=False) as fh:
        fh.write(WRK_SCRIPT % entries)
        script = fh.name
    try:
        out = subprocess.run([wrk, "-t", str(threads), "-c", str(clients), "-d", f"{duration_s:g}s", "-s", script,
                              f"http://127.0.0.1:{server.port}/"], capture_output=True, text=True, check=True).stdout
    finally:
        os.unlink(script)
    line = next(ln for ln in out.splitlines() if ln.startswith("MRI3D "))
    n, duration_us, non_2xx_3xx, socket_errors, p50, p90, p99, mx = line.split()[1:]
    seconds = int(duration_us) / 1e6
    return {"tool": f"wrk -t{threads} -c{clients} (Lua script cycling the requests)", "clients": clients,
            "duration_s": seconds, "requests": int(n), "requests_per_s": int(n) / seconds,
            "responses_not_2xx_3xx": int(non_2xx_3xx), "socket_errors": int(socket_errors),
            "latency_ms": {"p50": float(p50) / 1e3, "p90": float(p90) / 1e3, "p99": float(p99) / 1e3,
                           "max": float(mx) / 1e3}}


def throughput(server: Server, calls, clients: int, duration_s: float) -> dict:
    """wrk when installed, else the Python keep-alive client (the result says which)."""
    return wrk_throughput(server, calls, clients, duration_s) or python_throughput(server, calls, clients,
                                                                                    duration_s)


def measure_calls(pairs: int = 10, per_pair: int = 20, seed: int = 0) -> list[tuple[str, str, bytes]]:
    """Seeded automatic-matching point requests on the stored pairs (u 40-1300, v 40-330 px, like the
    Karlsruhe section of bench/measure.py)."""
    rng = np.random.default_rng(seed)
    calls = []
    for pair_id in range(1, pairs + 1):
        for _ in range(per_pair):
            body = {"pair_id": pair_id, "left_px": [float(rng.uniform(40, 1300)), float(rng.uniform(40, 330))]}
            calls.append(("POST", "/api/v1/measure/point", json.dumps(body).encode()))
    return calls
