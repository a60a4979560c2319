"""Heavy endpoints in their own bounded pool, so that cheap requests keep their latency.

A view decorated with :func:`heavy` (innermost, right above ``def``) is not run
in the server's request thread but in one of ``HEAVY_PROCESSES`` child
processes of the worker (default 0 in :func:`~mri3d.api.app.create_app`:
inline; ``mri3d serve`` uses 1 per worker). The children are started from a
clean fork server (never forked from the threaded worker), lowered in priority
(``os.nice(HEAVY_NICE)``, default 10) so the cheap requests keep the CPU, and
each runs one request at a time, in a copy of the request (path, query, Host,
headers, body) with the view's parsed arguments.

Bounds, each answered with RFC 9457 problem+json:

- at most ``HEAVY_PROCESSES`` running and ``HEAVY_QUEUE`` (default 4) waiting
  heavy requests per worker; one more is answered at once with 503
  ``urn:mri3d:problem:heavy-busy`` and ``Retry-After`` (``HEAVY_RETRY_AFTER_S``,
  default 10 s);
- a time budget per request, ``HEAVY_TIMEOUT_S`` (default 120 s, waiting
  included): past it the request is answered 503 ``urn:mri3d:problem:heavy-timeout``
  and the child running it is killed (the next heavy request gets a fresh one).

Results that depend only on stored data are cached on disk
(``AUDIT_CACHE_DIR``, default ``$XDG_CACHE_HOME/mri3d/audits``, i.e.
``~/.cache/mri3d/audits``; shared by the workers of one user on one machine;
used only when it is a directory of this user's that nobody else can read or
write, else nothing is cached; keyed by mri3d's version too): a view declares ``cache_key=fn(store, *args,
**kwargs)``, the version of the data its answer depends on (for the audits:
the pair's or the drive's images with their current pose ids, pose creation
times and files, and the drive's ingest and adjustment runs). A new pose, a
new pair or a new adjustment run changes the key; an unchanged drive is
audited once (a drive audit re-extracts SIFT on every pair: ~85 s).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import multiprocessing
import os
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from flask import current_app, request
from werkzeug.exceptions import HTTPException

from mri3d.api.context import close_store, get_store
from mri3d.errors import Mri3dError

HEAVY_DEFAULTS = {"HEAVY_PROCESSES": 0, "HEAVY_QUEUE": 4, "HEAVY_TIMEOUT_S": 120.0, "HEAVY_NICE": 10,
                  "HEAVY_RETRY_AFTER_S": 10, "AUDIT_CACHE_DIR": None, "AUDIT_CACHE_FILES": 512}
CHILD_START_TIMEOUT_S = 120.0
FORWARDED_HEADERS = ("Host", "Content-Type", "Accept", "Accept-Language", "Authorization", "User-Agent")

CACHE_FORMAT = 1  # bump when a cached answer's shape changes without a version change
_VIEWS: dict[str, object] = {}  # "module:qualname" -> the undecorated view, for the children to look up
_IN_CHILD = False


class HeavyUnavailable(Exception):
    """A heavy request the pool cannot take (queue full) or finish in its time budget: 503."""

    def __init__(self, slug: str, title: str, detail: str, retry_after_s: int | None):
        super().__init__(detail)
        self.slug, self.title, self.detail, self.retry_after_s = slug, title, detail, retry_after_s


# ---- the decorator ------------------------------------------------------------------------


def heavy(fn=None, *, cache_key=None):
    """Mark a view as heavy: run it in the worker's bounded, niced pool; ``cache_key`` caches its answer.

    ``cache_key(store, *args, **kwargs)`` returns a JSON-able value that changes whenever the answer
    would (None: do not cache this call). The view must return JSON-able data (not a Response).
    """
    def decorate(view):
        name = f"{view.__module__}:{view.__qualname__}"
        _VIEWS[name] = view

        @functools.wraps(view)
        def wrapper(*args, **kwargs):
            return runner().call(name, view, cache_key, args, kwargs)

        wrapper.mri3d_heavy = True
        return wrapper

    return decorate(fn) if fn is not None else decorate


def runner() -> "HeavyRunner":
    return current_app.extensions["mri3d_heavy"]


def register(app, factory) -> None:
    """Add the heavy-pool config defaults, the runner and the 503 problem handler to ``app``; ``factory``
    (config dict -> app, importable by name) builds the app in each heavy process."""
    for key, value in HEAVY_DEFAULTS.items():
        app.config.setdefault(key, value)
    app.extensions["mri3d_heavy"] = HeavyRunner(app, factory)
    app.register_error_handler(HeavyUnavailable, _on_unavailable)


def _on_unavailable(exc: HeavyUnavailable):
    from mri3d.api import problems

    headers = {"Retry-After": str(exc.retry_after_s)} if exc.retry_after_s else None
    return problems.problem(503, exc.detail, problems.TYPE_PREFIX + exc.slug, exc.title, headers=headers)


# ---- running ------------------------------------------------------------------------------


class HeavyRunner:
    """Per app (so per worker): the cache lookup, then the view inline or in the pool."""

    def __init__(self, app, factory):
        self.app, self.factory = app, factory
        self._pool: ChildPool | None = None
        self._lock = threading.Lock()

    @property
    def pool(self) -> "ChildPool":
        with self._lock:
            if self._pool is None:
                cfg = self.app.config
                self._pool = ChildPool(self.factory, child_config(cfg), int(cfg["HEAVY_PROCESSES"]),
                                       int(cfg["HEAVY_QUEUE"]), int(cfg["HEAVY_NICE"]), int(cfg["HEAVY_RETRY_AFTER_S"]))
            return self._pool

    def inline(self) -> bool:
        return _IN_CHILD or int(self.app.config["HEAVY_PROCESSES"]) <= 0

    def call(self, name, view, cache_key, args, kwargs):
        cache = None
        if cache_key is not None and not _IN_CHILD:
            store = get_store()
            version = cache_key(store, *args, **kwargs)
            if version is not None:
                cache = ResultCache(self.app.config, (CACHE_FORMAT, _code_version(), name, _location(store), version,
                                                      _jsonable(args), _jsonable(kwargs)))
                hit = cache.get()
                if hit is not None:
                    return hit
        if self.inline():
            result = view(*args, **kwargs)
        else:
            task = Task(name, _portable_files(args), _portable_files(kwargs), RequestCopy.of_current())
            close_store()  # a pooled (PostgreSQL) connection is not held while the child works (up to the budget)
            result = self.pool.run(task, float(self.app.config["HEAVY_TIMEOUT_S"]))
        if cache is not None:
            cache.put(result)
        return result

    def shutdown(self) -> None:
        with self._lock:
            if self._pool is not None:
                self._pool.shutdown()
                self._pool = None


def child_config(config) -> dict:
    """The picklable part of an app's config, for the children (who run their views inline)."""
    plain = (str, int, float, bool, type(None), tuple, list, dict)
    out = {k: v for k, v in config.items() if isinstance(v, plain) and k.isupper()}
    out["HEAVY_PROCESSES"] = 0
    return out


@dataclass(frozen=True)
class RequestCopy:
    """What a child needs to rebuild the request around the view: path, method, query, headers, body."""

    path: str
    base_url: str
    method: str
    query_string: str
    headers: tuple
    body: bytes

    @classmethod
    def of_current(cls) -> "RequestCopy":
        headers = tuple((h, request.headers[h]) for h in FORWARDED_HEADERS if h in request.headers)
        return cls(request.path, request.host_url.rstrip("/") + request.script_root, request.method,
                   request.query_string.decode("latin-1"), headers, request.get_data(cache=True))


@dataclass(frozen=True)
class FileCopy:
    """An uploaded file (werkzeug ``FileStorage``, as a parsed form holds it) as bytes, for the pipe."""

    data: bytes
    name: str | None
    filename: str | None
    content_type: str | None

    def storage(self):
        import io

        from werkzeug.datastructures import FileStorage

        return FileStorage(io.BytesIO(self.data), filename=self.filename, name=self.name,
                           content_type=self.content_type)


def _portable_files(value):
    """``value`` (view arguments) with every uploaded file replaced by a :class:`FileCopy`."""
    from werkzeug.datastructures import FileStorage

    if isinstance(value, FileStorage):
        position = value.stream.tell() if value.stream.seekable() else None
        data = value.read()
        if position is not None:
            value.stream.seek(position)
        return FileCopy(data, value.name, value.filename, value.content_type)
    if isinstance(value, dict):
        return {k: _portable_files(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_portable_files(v) for v in value)
    return value


def _restored_files(value):
    """The inverse of :func:`_portable_files`, in the heavy process."""
    if isinstance(value, FileCopy):
        return value.storage()
    if isinstance(value, dict):
        return {k: _restored_files(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_restored_files(v) for v in value)
    return value


@dataclass(frozen=True)
class Task:
    view: str
    args: tuple
    kwargs: dict
    request: RequestCopy


class ChildPool:
    """At most ``processes`` niced children, each running one task at a time; ``queue`` tasks may wait."""

    def __init__(self, factory, config: dict, processes: int, queue: int, nice: int, retry_after_s: int):
        self.factory = factory
        self.config, self.processes, self.nice, self.retry_after_s = config, max(processes, 1), nice, retry_after_s
        self._admitted = threading.BoundedSemaphore(self.processes + max(queue, 0))
        self._slots = threading.BoundedSemaphore(self.processes)
        self._idle: list[_Child] = []
        self._lock = threading.Lock()
        self.running = 0  # tasks in a child now (for tests and monitoring)
        self.waiting = 0  # admitted tasks waiting for a child
        self.started = 0  # children started so far (a killed one is replaced)
        self.tasks = 0    # tasks sent to a child so far

    def start(self) -> None:
        """Start every child now (they take a second or two to import mri3d) instead of on first use."""
        children = [self._new_child() for _ in range(self.processes - len(self._idle))]
        with self._lock:
            self._idle.extend(children)

    def run(self, task: Task, timeout_s: float):
        if not self._admitted.acquire(blocking=False):
            raise HeavyUnavailable("heavy-busy", "Server busy",
                                   f"this worker already runs or queues the most heavy requests it takes "
                                   f"({self.processes} running, the queue full); retry later", self.retry_after_s)
        deadline = time.monotonic() + timeout_s
        try:
            with self._count("waiting"):
                got_slot = self._slots.acquire(timeout=max(timeout_s, 0.0))
            if not got_slot:
                raise self._timeout(timeout_s, "waiting for a free heavy worker")
            try:
                return self._run_in_child(task, deadline, timeout_s)
            finally:
                self._slots.release()
        finally:
            self._admitted.release()

    def _run_in_child(self, task: Task, deadline: float, timeout_s: float):
        child = self._take()
        with self._lock:
            self.tasks += 1
        with self._count("running"):
            try:
                child.conn.send(task)
                if not child.conn.poll(max(deadline - time.monotonic(), 0.0)):
                    child.kill()
                    raise self._timeout(timeout_s, "running")
                status, payload = child.conn.recv()
            except (EOFError, OSError, BrokenPipeError) as exc:
                child.kill()
                raise HeavyUnavailable("heavy-failed", "Heavy worker failed",
                                       "the process running this request ended before answering; retry",
                                       self.retry_after_s) from exc
            except BaseException:
                child.kill()  # whatever else interrupted the exchange (pickling, an interrupt): never reuse it
                raise
        self._give_back(child)
        if status == "ok":
            return payload
        raise _rebuild_exception(payload)

    def _timeout(self, timeout_s: float, stage: str) -> HeavyUnavailable:
        return HeavyUnavailable("heavy-timeout", "Time budget exceeded",
                                f"the request exceeded this server's time budget for heavy requests "
                                f"({timeout_s:g} s, HEAVY_TIMEOUT_S) while {stage}; it was stopped",
                                self.retry_after_s)

    @contextlib.contextmanager
    def _count(self, name: str):
        """Count this task in ``running`` or ``waiting`` while the block runs."""
        with self._lock:
            setattr(self, name, getattr(self, name) + 1)
        try:
            yield
        finally:
            with self._lock:
                setattr(self, name, getattr(self, name) - 1)

    def _take(self) -> "_Child":
        with self._lock:
            while self._idle:
                child = self._idle.pop()
                if child.process.is_alive():
                    return child
                child.kill()
        return self._new_child()

    def _give_back(self, child: "_Child") -> None:
        with self._lock:
            self._idle.append(child)

    def _new_child(self) -> "_Child":
        child = _Child.start(self.factory, self.config, self.nice)
        with self._lock:
            self.started += 1
        return child

    def shutdown(self) -> None:
        with self._lock:
            children, self._idle = self._idle, []
        for child in children:
            child.kill()


@dataclass
class _Child:
    process: multiprocessing.Process
    conn: object

    @classmethod
    def start(cls, factory, config: dict, nice: int) -> "_Child":
        ctx = _context()
        parent_end, child_end = ctx.Pipe()
        process = ctx.Process(target=_child_main, args=(child_end, factory, config, nice), daemon=True,
                              name="mri3d-heavy")
        process.start()
        child_end.close()
        child = cls(process, parent_end)
        try:
            ready = parent_end.poll(CHILD_START_TIMEOUT_S) and parent_end.recv() == "ready"
        except (EOFError, OSError):
            ready = False  # it ended while starting (its app factory failed: its log says why)
        if not ready:
            child.kill()
            raise HeavyUnavailable("heavy-failed", "Heavy worker failed", "a heavy worker process did not start",
                                   10)
        return child

    def kill(self) -> None:
        try:
            self.process.kill()
            self.process.join(5)
        finally:
            self.conn.close()


_CTX = None


def _context():
    """The fork-server context: children fork from a clean, single-threaded server that has imported the app."""
    global _CTX
    if _CTX is None:
        _CTX = multiprocessing.get_context("forkserver")
        _CTX.set_forkserver_preload(["mri3d.api.app"])
    return _CTX


# ---- in the child -------------------------------------------------------------------------


def _child_main(conn, factory, config: dict, nice: int) -> None:
    """A heavy worker: lower the priority, build the app (``factory(config)``), then run tasks until the pipe
    closes."""
    global _IN_CHILD
    _IN_CHILD = True
    os.environ["MRI3D_PG_PAIR_ROWS"] = "0"  # few requests and long idle spells: no listener session of its own
    if nice:
        os.nice(nice)
    app = factory(config)
    if config.get("HEAVY_WARM_INDEX"):
        _warm_index(app)
    conn.send("ready")
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        conn.send(_execute(app, task))


def _warm_index(app) -> None:
    """Load the relocalisation index now (mri3d serve): the first relocalisation need not build it."""
    from mri3d.relocalize.retrieval import index_for

    try:
        with app.app_context():
            index_for(get_store())
    except Exception:  # noqa: BLE001 - a relocalisation request will say what is wrong
        app.logger.exception("heavy worker: the relocalisation index could not be loaded")


def _execute(app, task: Task) -> tuple:
    r = task.request
    try:
        with app.test_request_context(r.path, base_url=r.base_url, method=r.method, query_string=r.query_string,
                                      headers=list(r.headers), data=r.body):
            return "ok", _VIEWS[task.view](*_restored_files(task.args), **_restored_files(task.kwargs))
    except Exception as exc:  # noqa: BLE001 - sent to the parent, which answers it as it would inline
        if not isinstance(exc, (Mri3dError, HTTPException)):
            app.logger.exception("heavy worker: %s %s failed", r.method, r.path)  # the traceback stays here
        return "error", _portable_exception(exc)


def _portable_exception(exc: Exception) -> tuple:
    """(class, args, attributes) of an exception, if they survive pickling; else a generic failure."""
    import pickle

    payload = (type(exc), exc.args, {k: v for k, v in vars(exc).items() if not k.startswith("__")})
    try:
        pickle.dumps(payload)
        return payload
    except Exception:  # noqa: BLE001
        return RuntimeError, (f"{type(exc).__name__}: {exc}",), {}


def _rebuild_exception(payload: tuple) -> Exception:
    cls, args, attrs = payload
    exc = cls.__new__(cls)
    exc.args = args
    exc.__dict__.update(attrs)
    return exc


# ---- the result cache ---------------------------------------------------------------------


def _location(store) -> str:
    return str(getattr(store, "location", None) or getattr(store, "path", ""))


def _jsonable(value):
    """``value`` with numpy scalars and arrays as plain numbers and lists (for keys and cached JSON)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if hasattr(value, "tolist"):
        return value.tolist()
    return value


def _code_version() -> str:
    """mri3d's version: an upgrade does not serve answers an older version cached."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("mri3d")
    except PackageNotFoundError:
        return "unknown"


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/mri3d/audits`` (default ``~/.cache/mri3d/audits``): the user's own, not a shared /tmp."""
    base = os.environ.get("XDG_CACHE_HOME") or (Path.home() / ".cache")
    return Path(base) / "mri3d" / "audits"


def private_folder(folder: Path) -> bool:
    """Create ``folder`` (mode 0700) if missing; True only if it is a real directory (not a symlink) owned by this
    user that nobody else may write or read: a cache anyone else can write could serve forged answers, and
    pruning a folder one was pointed at could delete others' files."""
    import stat

    try:
        folder.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        folder.mkdir(mode=0o700, exist_ok=True)
        st = os.lstat(folder)
    except OSError:
        return False
    return stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid() and not st.st_mode & 0o077


class ResultCache:
    """One cached answer on disk: ``<dir>/<sha256 of the key>.json``, written atomically, in a private folder
    (:func:`private_folder`; any other folder is not used: no caching)."""

    def __init__(self, config, key):
        self.folder = Path(config.get("AUDIT_CACHE_DIR") or default_cache_dir())
        self.usable = private_folder(self.folder)
        self.max_files = int(config.get("AUDIT_CACHE_FILES", 512))
        digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()
        self.path = self.folder / f"{digest}.json"

    def get(self):
        if not self.usable:
            return None
        try:
            return json.loads(self.path.read_text())
        except (OSError, ValueError):
            return None

    def put(self, result) -> None:
        try:
            text = json.dumps(_jsonable(result))
        except (TypeError, ValueError):
            return  # not JSON data (a Response): not cached
        if not self.usable:
            return
        tmp = None
        try:
            fd, tmp = tempfile.mkstemp(dir=self.folder, prefix=".tmp-")
            with os.fdopen(fd, "w") as fh:
                fh.write(text)
            os.replace(tmp, self.path)
            tmp = None
            self._prune()
        except OSError:
            return  # a cache that cannot be written is no cache
        finally:
            if tmp is not None:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)

    def _prune(self) -> None:
        files = sorted(self.folder.glob("*.json"), key=lambda p: p.stat().st_mtime)
        for old in files[:max(len(files) - self.max_files, 0)]:
            old.unlink(missing_ok=True)


# ---- the audits' cache keys ---------------------------------------------------------------


def _images_version(store, image_ids) -> list:
    """Per image: id, current pose id and its creation time, file: what an audit of these images reads."""
    return [[r["id"], r.get("pose_id"), r.get("pose_created_at"), r.get("blob_sha256")]
            for r in store.get_images(list(image_ids))]


def pair_version(store, pair_id: int, *args, **kwargs):
    """The data a pair's audit depends on (None for an unknown pair: the view answers 404 itself)."""
    pair = store.get_pair(int(pair_id)) if int(pair_id) < 2**63 else None
    if pair is None:
        return None
    return _images_version(store, [pair["left_image_id"], pair["right_image_id"]])


def drive_version(store, drive: str, *args, **kwargs):
    """The data a drive's audit depends on: its images and poses, ingest runs and adjustment runs."""
    row = store.find_drive(str(drive))
    if row is None:
        return None
    ids = [r["id"] for r in store.image_ids(row["id"])]
    runs = store.adjustment_runs(row["id"])
    return {"drive": row["id"], "images": _images_version(store, ids), "pairs": store.pair_count(row["id"]),
            "ingest_runs": [r["id"] for r in store.ingest_runs(row["id"])],
            "adjustment_runs": [r.get("id") for r in runs]}
