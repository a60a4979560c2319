"""RFC 9457 problem details: the one error shape of the HTTP API.

Every error response is ``application/problem+json`` with ``type``, ``title``,
``status``, ``detail`` and ``instance`` (the request path). Input errors add
``field`` (the first offending field) and ``invalid_params: [{"name",
"reason"}]`` (all of them). No response carries a traceback; unexpected
exceptions are logged and answered with a bare 500.

::

    cause                                         status  type
    InputError, APIFlask validation (limit=abc)   400     urn:mri3d:problem:invalid-input
    NotFoundError (unknown id or drive)           404     urn:mri3d:problem:not-found
    PayloadTooLargeError                          413     urn:mri3d:problem:payload-too-large
    DatumError                                    422     urn:mri3d:problem:datum-refused
    GeometryError (PoseRejected adds ``code``)    422     urn:mri3d:problem:geometry-refused
    any other Mri3dError                          422     urn:mri3d:problem:refused
    StorageError, DatabaseError (mri3d.storage)   503     urn:mri3d:problem:storage-unavailable
    unknown route, wrong method, body too large   404, 405, 413   about:blank
    anything else                                 500     about:blank

Every input error is a 400, even a well-formed request whose values are out
of range (``near=91,0``): the client must change the request either way, and
one status keeps clients simple. 422 is kept for requests that are valid but
whose honest answer mri3d refuses (a datum it cannot convert, geometry it
cannot trust).
"""

from __future__ import annotations

from http import HTTPStatus

from flask import current_app, request
from werkzeug.exceptions import default_exceptions

from mri3d.errors import (
    DatumError,
    GeometryError,
    InputError,
    Mri3dError,
    NotFoundError,
    PayloadTooLargeError,
    StorageError,
    UnsupportedMediaError,
)
from mri3d.storage import DatabaseError

MEDIA_TYPE = "application/problem+json"
TYPE_PREFIX = "urn:mri3d:problem:"

# (exception class, status, type slug, title); the first match wins, so subclasses come first.
DOMAIN_PROBLEMS = [
    (NotFoundError, 404, "not-found", "Not found"),
    (PayloadTooLargeError, 413, "payload-too-large", "Payload too large"),
    (UnsupportedMediaError, 415, "unsupported-media-type", "Unsupported media type"),
    (InputError, 400, "invalid-input", "Invalid input"),
    (DatumError, 422, "datum-refused", "Datum conversion refused"),
    (GeometryError, 422, "geometry-refused", "Geometry refused"),
    (StorageError, 503, "storage-unavailable", "Storage unavailable"),
    (Mri3dError, 422, "refused", "Request refused"),
]
STORAGE_DETAIL = "the database or the image store is unavailable; the reason is in the server log"


def problem(status: int, detail: str, type_: str = "about:blank", title: str | None = None,
            headers=None, **extra):
    """A problem+json response; ``title`` defaults to the HTTP reason phrase."""
    body = {"type": type_, "title": title or HTTPStatus(status).phrase, "status": status, "detail": detail,
            "instance": request.path, **extra}
    response = current_app.response_class(current_app.json.dumps(body), status=status, mimetype=MEDIA_TYPE)
    for name, value in dict(headers or {}).items():
        if name.lower() != "content-type":
            response.headers[name] = value
    return response


def input_problem(status: int, slug: str, title: str, params: list[tuple[str | None, str]], **extra):
    """A problem naming the offending fields: ``params`` is [(field, reason), ...]."""
    detail = "; ".join(f"{name}: {reason}" if name else reason for name, reason in params)
    return problem(status, detail, TYPE_PREFIX + slug, title, field=params[0][0] if params else None,
                   invalid_params=[{"name": name, "reason": reason} for name, reason in params if name],
                   **extra)


def _flatten(messages, prefix: str = "") -> list[tuple[str, str]]:
    """marshmallow's {field: [message, ...] | {index: [...]}} as [(field, message), ...]."""
    if isinstance(messages, dict):
        out = []
        for key, value in messages.items():
            out += _flatten(value, f"{prefix}.{key}" if prefix else str(key))
        return out
    if isinstance(messages, (list, tuple)):
        return [pair for m in messages for pair in _flatten(m, prefix)]
    return [(prefix, str(messages))]


def _validation_params(detail) -> list[tuple[str, str]] | None:
    """The fields of an APIFlask validation error ({location: {field: [messages]}}), else None."""
    if not (isinstance(detail, dict) and detail and all(isinstance(v, dict) for v in detail.values())):
        return None
    return [pair for per_location in detail.values() for pair in _flatten(per_location)]


def _http_detail(error) -> str:
    """The most specific text about an HTTPError: its own detail or message, else one for its status."""
    status, headers = error.status_code, error.headers
    if isinstance(error.detail, str) and error.detail:
        return error.detail
    exc_class = default_exceptions.get(status)
    if error.message and error.message not in (HTTPStatus(status).phrase, getattr(exc_class, "name", None)):
        return error.message  # abort(status, "message")
    if status == 404:
        return f"no route {request.path}"
    if status == 405:
        allowed = dict(headers or {}).get("Allow")
        return f"{request.method} is not allowed on {request.path}" + (f"; allowed: {allowed}" if allowed else "")
    if status == 413:
        return f"the request body is larger than {current_app.config['MAX_CONTENT_LENGTH']} bytes"
    return exc_class.description if exc_class else HTTPStatus(status).phrase


def on_http_error(error):
    """APIFlask's error processor: HTTP errors from Werkzeug, ``abort`` and request validation."""
    params = _validation_params(error.detail)
    if params:
        return input_problem(error.status_code, "invalid-input", "Invalid input", params, headers=error.headers)
    return problem(error.status_code, _http_detail(error), headers=error.headers)


def on_domain_error(exc: Mri3dError):
    status, slug, title = next(row[1:] for row in DOMAIN_PROBLEMS if isinstance(exc, row[0]))
    extra = {"code": exc.code} if getattr(exc, "code", None) else {}
    if isinstance(exc, InputError):
        return input_problem(status, slug, title, [(exc.field, exc.reason)], **extra)
    if isinstance(exc, StorageError):
        current_app.logger.error("storage unavailable on %s %s: %s", request.method, request.path, exc)
        return problem(status, STORAGE_DETAIL, TYPE_PREFIX + slug, title)
    detail = f"{exc.field}: {exc.reason}" if exc.field else exc.reason
    return problem(status, detail, TYPE_PREFIX + slug, title, field=exc.field, **extra)


def on_database_error(exc: DatabaseError):
    return on_domain_error(StorageError(str(exc)))


def on_unexpected_error(exc: Exception):
    current_app.logger.exception("unhandled error on %s %s", request.method, request.path)
    return problem(500, "an unexpected error occurred; it has been logged")


def problem_content_types(spec: dict) -> dict:
    """OpenAPI spec processor: error responses are documented as application/problem+json."""
    for path_item in spec.get("paths", {}).values():
        for operation in path_item.values():
            for status, response in operation.get("responses", {}).items():
                content = response.get("content", {})
                if str(status)[0] in "45" and "application/json" in content:
                    content[MEDIA_TYPE] = content.pop("application/json")
    return spec


def register(app) -> None:
    """Route every error of ``app`` through problem+json."""
    app.error_processor(on_http_error)
    app.register_error_handler(Mri3dError, on_domain_error)
    app.register_error_handler(DatabaseError, on_database_error)
    app.register_error_handler(Exception, on_unexpected_error)
    app.spec_processor(problem_content_types)
