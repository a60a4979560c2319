"""Mixed load on a served database: 8 clients, every endpoint's p50/p99, both backends.

The server is started as a user starts it (``mri3d serve --workers 2``, access log on, one niced heavy
process per worker) on the demo data: SQLite, and PostgreSQL through a throwaway cluster
(tests/pgcluster.py; skipped when not installed). 8 client threads, each with its own kept-alive
connection, draw requests from a fixed seeded mix for ``--duration`` seconds:

- ``GET /api/v1/pairs`` (a page of 10 near a point, or by drive)  30 %
- ``GET /api/v1/pairs/{id}``                                      20 %
- ``POST /api/v1/measure/point`` (automatic matching)               30 %
- ``GET /api/v1/health``                                           15 %
- heavy: ``GET /api/v1/audit/pairs/{id}`` (cached after its first computation),
  ``GET /api/v1/audit/drives/{drive}`` and ``POST /api/v1/relocalize`` with a stored photo   5 %

Heavy requests answered 503 (the pool's queue is full) are counted per status, as every other answer.
Target (issue 14): ``/pairs`` p99 under 50 ms under this load. Output: bench/results/load.json with the
per-endpoint p50/p90/p99 (ms) and status counts, per backend, with date, commit, machine and load average.

    python bench/load.py [--duration 30] [--backends sqlite,postgresql] [--out bench/results/load.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.http_server import Server, backend, measure_calls, percentiles_ms, provenance, run_clients  # noqa: E402

DRIVE = "2010_03_09_drive_0023"
TARGET_PAIRS_P99_MS = 50.0
MIX = (("pairs", 0.30), ("pair", 0.20), ("measure", 0.30), ("health", 0.15), ("heavy", 0.05))


def multipart(photo: bytes) -> tuple[bytes, str]:
    """A multipart/form-data body with the photo and a prior near the drive."""
    boundary = uuid.uuid4().hex
    prior = json.dumps({"lat_deg": 49.0113716, "lon_deg": 8.3642036, "radius_m": 200})
    body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"prior\"\r\n\r\n{prior}\r\n"
            f"--{boundary}\r\nContent-Disposition: form-data; name=\"photo\"; filename=\"photo.png\"\r\n"
            f"Content-Type: image/png\r\n\r\n").encode() + photo + f"\r\n--{boundary}--\r\n".encode()
    return body, f"multipart/form-data; boundary={boundary}"


def stored_photo() -> bytes:
    """The first bundled Karlsruhe left image (a photo of a place the database knows)."""
    manifest = json.loads((ROOT / "fixtures" / "karlsruhe" / "manifest.json").read_text())
    pairs = manifest.get("pairs") or manifest.get("frames") or []
    left = pairs[0]["left"] if pairs else None
    path = (ROOT / "fixtures" / "karlsruhe" / left) if left else next((ROOT / "fixtures" / "karlsruhe").rglob("*.png"))
    return path.read_bytes()


def draw(rng: np.random.Generator, measure, photo_body) -> tuple[str, str, str, bytes | None, dict]:
    """(endpoint name, method, path, body, headers) of one request of the mix."""
    kind = rng.choice([k for k, _ in MIX], p=[w for _, w in MIX])
    if kind == "pairs":
        if rng.random() < 0.5:
            lat, lon = 49.0113716 + rng.normal(0, 1e-4), 8.3642036 + rng.normal(0, 1e-4)
            return "pairs", "GET", f"/api/v1/pairs?near={lat:.7f},{lon:.7f}&radius_m=500&limit=10", None, {}
        return "pairs", "GET", f"/api/v1/pairs?drive={DRIVE}&limit=10&offset={int(rng.integers(0, 10))}", None, {}
    if kind == "pair":
        return "pair", "GET", f"/api/v1/pairs/{int(rng.integers(1, 11))}", None, {}
    if kind == "measure":
        _, path, body = measure[int(rng.integers(len(measure)))]
        return "measure", "POST", path, body, {}
    if kind == "health":
        return "health", "GET", "/api/v1/health", None, {}
    which = rng.random()
    if which < 0.5:
        return "audit_pair", "GET", f"/api/v1/audit/pairs/{int(rng.integers(1, 11))}", None, {}
    if which < 0.75:
        return "audit_drive", "GET", f"/api/v1/audit/drives/{DRIVE}", None, {}
    body, content_type = photo_body
    return "relocalize", "POST", "/api/v1/relocalize", body, {"Content-Type": content_type}


def run_load(server: Server, clients: int, duration_s: float, seed: int) -> dict:
    measure = measure_calls()
    photo_body = multipart(stored_photo())

    def mix(k: int):
        rng = np.random.default_rng(seed + k)
        return lambda: draw(rng, measure, photo_body)

    workers_seen: dict = {}
    elapsed, times, statuses = run_clients(server, clients, duration_s, mix, workers_seen)
    per = {name: {**percentiles_ms(t), "statuses": statuses[name]} for name, t in sorted(times.items())}
    total = sum(len(t) for t in times.values())
    return {"clients": clients, "duration_s": elapsed, "requests": total, "requests_per_s": total / elapsed,
            "endpoints": per, "clients_by_worker": clients_by_worker(workers_seen),
            "answers_by_client_and_worker": {str(k): v for k, v in sorted(workers_seen.items())}}


def clients_by_worker(workers_seen: dict) -> list[int]:
    """How many clients each worker answered most of, largest first (e.g. [6, 2]: a worker admits at most
    --heavy-processes + --heavy-queue heavy requests, so the spread decides how many are refused busy)."""
    counts: dict[str, int] = {}
    for answered in workers_seen.values():
        if answered:
            main = max(answered, key=answered.get)
            counts[main] = counts.get(main, 0) + 1
    return sorted(counts.values(), reverse=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--backends", default="sqlite,postgresql")
    parser.add_argument("--seed", type=int, default=14)
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "load.json"))
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="mri3d-bench-load-"))
    result = {**provenance(), "mix": dict(MIX), "target_pairs_p99_ms": TARGET_PAIRS_P99_MS,
              "server": f"mri3d serve --workers {args.workers} (threads 4, heavy processes 1 per worker, niced)",
              "backends": {}}
    for name in args.backends.split(","):
        with backend(name, work) as (db, images_dir):
            if db is None:
                result["backends"][name] = {"skipped": images_dir}
                continue
            server = Server(db, images_dir, workers=args.workers, log=work / f"serve-{name}.log")
            try:
                out = run_load(server, args.clients, args.duration, args.seed)
            finally:
                server.stop()
        pairs = out["endpoints"].get("pairs", {})
        out["pairs_p99_ms"] = pairs.get("p99")
        out["meets_pairs_p99"] = pairs.get("p99") is not None and pairs["p99"] < TARGET_PAIRS_P99_MS
        result["backends"][name] = out
        print(f"[bench] load {name}: {out['requests_per_s']:.0f} req/s; /pairs p50 {pairs.get('p50', 0):.1f} ms, "
              f"p99 {pairs.get('p99', 0):.1f} ms; clients by worker {out['clients_by_worker']}", file=sys.stderr)
    result["load_average_after"] = list(__import__("os").getloadavg())
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
