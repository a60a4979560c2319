"""Command line: ``mri3d serve``, the composition root: the only module of mri3d that imports the HTTP app.

The API is served by gunicorn: ``--workers`` processes (each with its own app,
caches, heavy pool and relocalisation index), each answering ``--threads``
requests at a time (gthread workers). Before the workers fork, the database is
migrated and the relocalisation index built once (the workers' heavy processes
then load it from the database and rebuild it only when images arrive:
``mri3d.relocalize.retrieval`` keys it on ``retrieval_generation``). The port is
tried first, so a port in use (or one that cannot be bound) is a one-line error
before any worker starts. One access-log line per request goes to stdout
(``--no-access-log`` to silence it).
"""

from __future__ import annotations

import os
import socket
from urllib.parse import urlsplit

import click

from mri3d.cli import common
from mri3d.cli.common import db_option, main, open_store, reports_errors
from mri3d.cli.tokens import exposure_warning
from mri3d.db.common import is_url, redact
from mri3d.errors import InputError

ACCESS_LOG_FORMAT = '%(h)s %(t)s "%(r)s" %(s)s %(b)s %(M)sms %(p)s'
"""One line a request: peer, time, request line, status, bytes, duration in milliseconds, worker pid."""

WILDCARD_HOSTS = ("0.0.0.0", "::", "")


@main.command("serve")
@db_option
@click.option("--host", default="127.0.0.1", show_default=True, help="Interface to bind; loopback unless told.")
@click.option("--port", type=int, default=8000, show_default=True, help="TCP port, 1-65535.")
@click.option("--workers", type=click.IntRange(1, 64), default=1, show_default=True,
              help="Worker processes (gunicorn); about one per CPU core.")
@click.option("--threads", type=click.IntRange(1, 256), default=4, show_default=True,
              help="Cheap requests each worker answers at a time (threads of one process: they share its caches); "
                   "each worker has --heavy-processes + --heavy-queue threads more for the heavy requests.")
@click.option("--timeout", type=click.IntRange(1, 86400), default=120, show_default=True,
              help="Seconds: a worker that stops responding this long is restarted, and the time budget of a "
                   "heavy request (audits, relocalisation) unless --heavy-timeout.")
@click.option("--heavy-processes", type=click.IntRange(0, 32), default=1, show_default=True,
              help="Niced processes per worker that run the heavy requests (0: in the request thread).")
@click.option("--heavy-queue", type=click.IntRange(0, 10000), default=4, show_default=True,
              help="Heavy requests that may wait per worker; one more is answered 503 with Retry-After.")
@click.option("--heavy-timeout", type=click.FloatRange(min=0.1), default=None,
              help="Seconds a heavy request may take, waiting included (503 past it). [default: --timeout]")
@click.option("--public-url", default=None,
              help="The origin clients reach the server at (https://host[:port]), for the `next` links. Default: "
                   "http://HOST:PORT, or links relative to the server's root behind a proxy or on a wildcard host.")
@click.option("--proxy-hops", type=click.IntRange(0, 10), default=0, show_default=True,
              help="Reverse proxies in front that set X-Forwarded-For/-Proto/-Host/-Port/-Prefix (0: trust none).")
@click.option("--forwarded-allow-ips", default="127.0.0.1,::1", show_default=True,
              help="Peers whose X-Forwarded-* headers are trusted (comma-separated; '*': any) when --proxy-hops > 0.")
@click.option("--access-log/--no-access-log", default=True, show_default=True,
              help="One line per request on stdout.")
@click.option("--require-token-for-reads", is_flag=True,
              help="Reads need a live token too (any role); writes always need an editor token.")
@reports_errors
def serve(db_path, host, port, workers, threads, timeout, heavy_processes, heavy_queue, heavy_timeout, public_url,
          proxy_hops, forwarded_allow_ips, access_log, require_token_for_reads):
    """Serve the HTTP API with gunicorn (--workers processes x --threads threads)."""
    location = db_path if is_url(str(db_path)) else os.path.abspath(db_path)
    images_dir = _images_dir()
    if not 1 <= port <= 65535:  # checked here, not by click, so that it is one line like every other refusal
        raise InputError(f"{port} is not a TCP port (1-65535)", "port")
    check_forwarded_allow_ips(forwarded_allow_ips)
    check_port_free(host, port)
    # a worker's threads, its heavy requests' threads and one spare: no thread waits for a PostgreSQL connection
    os.environ.setdefault("MRI3D_PG_POOL_SIZE", str(threads + heavy_threads(heavy_processes, heavy_queue) + 1))
    os.environ.setdefault("MRI3D_PG_PAIR_ROWS", "1")  # PostgreSQL: workers keep pair rows (README: Pair rows)
    with open_store(db_path) as store:  # create and migrate before the workers fork
        from mri3d.relocalize.retrieval import index_for

        index_for(store)  # build the relocalisation index now, not in the first query (4 s at 10,000 images)
        warning = exposure_warning(store, host)
    if is_url(str(db_path)):  # the workers fork from this process: no pool (threads, sessions) left in it
        from mri3d.db.postgres import release

        release(str(db_path))
    if warning:
        click.echo(warning, err=True)
    config = {
        "DB_PATH": location, "IMAGES_DIR": images_dir, "REQUIRE_TOKEN_FOR_READS": require_token_for_reads,
        "PUBLIC_URL": public_origin(public_url, host, port, proxy_hops),
        "PROXY_HOPS": proxy_hops, "FORWARDED_ALLOW_IPS": forwarded_allow_ips,
        "HEAVY_PROCESSES": heavy_processes, "HEAVY_QUEUE": heavy_queue,
        "HEAVY_TIMEOUT_S": float(heavy_timeout if heavy_timeout is not None else timeout),
        "HEAVY_WARM_INDEX": True,
    }
    url = f"http://{_url_host(host)}:{port}"
    click.echo(f"mri3d: serving {redact(str(db_path))} on {url}/api/v1/ with {workers} worker(s) x {threads} thread(s) "
               f"(OpenAPI: /api/v1/openapi.json; the measuring page: {url}/)")
    options = {
        "bind": f"{_url_host(host)}:{port}", "workers": workers, "worker_class": "gthread",
        "threads": threads + heavy_threads(heavy_processes, heavy_queue),
        "timeout": timeout, "graceful_timeout": min(timeout, 30), "keepalive": 5,
        "accesslog": "-" if access_log else None, "access_log_format": ACCESS_LOG_FORMAT, "errorlog": "-",
        "loglevel": "info", "secure_scheme_headers": {},  # X-Forwarded-*: api/proxy.py, from trusted peers only
        "forwarded_allow_ips": forwarded_allow_ips, "proc_name": "mri3d",
        # gunicorn >= 25.1 opens a control socket at one path per user ($XDG_RUNTIME_DIR or ~/.gunicorn): two
        # servers of one user would take it from each other, and mri3d does not use it
        "control_socket_disable": True,
        # Each worker listens on its own SO_REUSEPORT socket and the kernel spreads new connections over them.
        # On one shared socket the workers race to accept, and kept-alive clients that connect together often
        # all land in one worker: 8 wrk clients got 120-155 measurements/s that way against 353-369 split 4-4
        # (bench/measure.py, 2 workers on 2 cores). The port check above still refuses a port in use.
        "reuse_port": True,
    }
    import mri3d.api.app  # noqa: F401  imported once here: the forked workers only build their app (~50 ms)

    gunicorn_server(config, options).run()


def heavy_threads(heavy_processes: int, heavy_queue: int) -> int:
    """Threads a worker gets on top of --threads for its heavy requests: each running or waiting heavy request
    holds a thread (blocked on its process or its place in the queue), so without these a worker whose heavy
    slots are all taken would have no thread left for the cheap requests."""
    return heavy_processes + heavy_queue if heavy_processes > 0 else 0


def _images_dir() -> str | None:
    getter = getattr(common, "images_dir", None)
    value = getter() if getter is not None else None
    return value or os.environ.get("MRI3D_IMAGES_DIR") or None


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def check_port_free(host: str, port: int) -> None:
    """Bind ``host:port`` once (as gunicorn will, with SO_REUSEADDR); InputError naming --port if it cannot."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        infos = socket.getaddrinfo(host or None, port, family, socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise InputError(f"cannot resolve {host!r}: {exc.strerror}", "host") from None
    with socket.socket(infos[0][0], socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(infos[0][4])
        except OSError as exc:
            reason = "already in use" if exc.errno == 98 else (exc.strerror or str(exc))
            raise InputError(f"cannot listen on {_url_host(host)}:{port}: {reason}", "port") from None


def check_forwarded_allow_ips(value: str) -> None:
    """InputError naming --forwarded-allow-ips unless every entry is '*', an IP address or a network."""
    from mri3d.api.proxy import TrustedProxyFix

    try:
        TrustedProxyFix(None, 1, value)
    except ValueError as exc:
        raise InputError(f"must be '*' or comma-separated IP addresses or networks: {exc}",
                         "forwarded_allow_ips") from None


def public_origin(public_url: str | None, host: str, port: int, proxy_hops: int) -> str:
    """The app's PUBLIC_URL: the given origin (checked), else http://host:port, else "" (relative links)."""
    if public_url is not None:
        parts = urlsplit(public_url)
        if parts.scheme not in ("http", "https") or not parts.hostname or parts.query or parts.fragment \
                or parts.path not in ("", "/"):
            raise InputError("must be an origin such as https://mri3d.example.org or http://host:8000 (no path)",
                             "public_url")
        return f"{parts.scheme}://{parts.netloc}"
    if proxy_hops or host in WILDCARD_HOSTS:
        return ""  # the host clients use is not known here: links relative to the server's root
    return f"http://{_url_host(host)}:{port}"


def gunicorn_server(app_config: dict, options: dict):
    """gunicorn with mri3d's app factory: each worker builds its own app after the fork. gunicorn is imported
    here, when a server starts, not with the command line."""
    from gunicorn.app.base import BaseApplication

    class Mri3dServer(BaseApplication):
        def __init__(self):
            self.app_config = app_config
            self.options = options
            super().__init__()

        def load_config(self):
            for key, value in self.options.items():
                if value is not None and key in self.cfg.settings:  # a setting this gunicorn does not know: skipped
                    self.cfg.set(key, value)

        def load(self):
            return worker_app(self.app_config)

    return Mri3dServer()


def worker_app(config: dict):
    """The app of one worker process, OpenCV single-threaded (the workers and threads are the parallelism).

    The worker's heavy processes start with its first heavy request (a second or two: they import mri3d),
    not at boot, so that starting the server does not compete with its first cheap requests.
    """
    import cv2

    from mri3d.api.app import create_app

    cv2.setNumThreads(1)
    return create_app(config)
