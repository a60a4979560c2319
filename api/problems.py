"""RFC 9457 problem details: the one error shape of the HTTP API.

Every error response is ``application/problem+json`` with ``type``, ``title``,
``status``, ``detail`` and ``instance`` (the request path). Input errors add
``field`` (the first offending field) and ``invalid_params: [{"name",
"reason"}]`` (all of them). No response carries a traceback; unexpected
exceptions are logged and answered with a bare 500.

::

    cause                                         status  type
    the request breaks the OpenAPI document       400     urn:mri3d:problem:invalid-input
      (APIFlask validation: limit=abc, limit=0,
      near=91,0, a dist of 6 coefficients, JSON
      nested too deep or not JSON)
    InputError of a route without an input schema 400     urn:mri3d:problem:invalid-input
    NotFoundError (unknown id or drive)           404     urn:mri3d:problem:not-found
    PayloadTooLargeError, a JSON body over        413     urn:mri3d:problem:payload-too-large
      MAX_JSON_LENGTH, an image over MAX_PIXELS
    UnsupportedMediaError (an upload that is      415     urn:mri3d:problem:unsupported-media-type
      not an image)
    InputError raised after the request passed    422     urn:mri3d:problem:input-refused
      its schema (near without radius_m, a pixel
      outside that pair's image, an unknown CRS,
      exclude naming every control point)
    DatumError                                    422     urn:mri3d:problem:datum-refused
    GeometryError (PoseRejected adds ``code``)    422     urn:mri3d:problem:geometry-refused
    any other Mri3dError                          422     urn:mri3d:problem:refused
    StorageError, DatabaseError (mri3d.storage)   503     urn:mri3d:problem:storage-unavailable
    unknown route, wrong method, body too large   404, 405, 413   about:blank
    anything else                                 500     about:blank

400 means exactly "the OpenAPI document forbids this request": every type,
range, length, pattern and either/or rule the server checks first is in the
request schemas (so schemathesis' positive and negative data checks hold).
A request the document allows but mri3d refuses is a 422: rules that join
fields (``near`` needs ``radius_m``; a box's min <= max), values that depend
on the stored data (a pixel outside that pair's image, an image of another
project) or on PROJ (an unknown CRS), and answers mri3d cannot trust (a datum
it cannot convert, geometry). Both name the ``field``.

JSON is strict both ways: a body nested deeper than Python's parser goes is a
400, not a RecursionError; the encoder refuses NaN and Infinity
(``allow_nan=False``), and should a non-finite float reach it, it is written
as null (logged as a bug) rather than as invalid JSON.
"""

from __future__ import annotations

import math
from http import HTTPStatus

from flask import current_app, request
from flask.json.provider import DefaultJSONProvider
from werkzeug.exceptions import default_exceptions

from mri3d.api.schemas import add_schema_rules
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
    (InputError, 400, "invalid-input", "Invalid input"),  # 422 input-refused after a schema passed (below)
    (DatumError, 422, "datum-refused", "Datum conversion refused"),
    (GeometryError, 422, "geometry-refused", "Geometry refused"),
    (StorageError, 503, "storage-unavailable", "Storage unavailable"),
    (Mri3dError, 422, "refused", "Request refused"),
]
STORAGE_DETAIL = "the database or the image store is unavailable; the reason is in the server log"
REFUSED_INPUT = (422, "input-refused", "Input refused")
MAX_JSON_LENGTH = 1024 * 1024  # bytes of a JSON body (app config MAX_JSON_LENGTH); uploads: MAX_CONTENT_LENGTH


class StrictJSONProvider(DefaultJSONProvider):
    """Flask's JSON with ``allow_nan=False``: the API never writes NaN or Infinity (not JSON, RFC 8259).

    Views and services map their non-finite figures to null themselves; should one slip through, the
    encoder logs it and writes null there instead of failing the response or sending invalid JSON.
    """

    def dumps(self, obj, **kwargs):
        kwargs.setdefault("allow_nan", False)
        try:
            return super().dumps(obj, **kwargs)
        except ValueError as exc:  # "Out of range float values are not JSON compliant"
            if "JSON compliant" not in str(exc):
                raise
            self._app.logger.error("non-finite number in a response to %s %s: written as null",
                                   request.method if request else "-", request.path if request else "-")
            return super().dumps(finite_or_none(obj), **kwargs)


def finite_or_none(obj):
    """``obj`` with every NaN or infinite float replaced by None (dicts, lists and tuples walked)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v) for v in obj]
    return obj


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


def _passed_a_schema() -> bool:
    """True when this request's view declares input schemas (APIFlask ran them before the view did)."""
    view = current_app.view_functions.get(request.endpoint) if request.endpoint else None
    return bool(getattr(view, "_spec", {}).get("args") or getattr(view, "_spec", {}).get("body"))


def on_domain_error(exc: Mri3dError):
    status, slug, title = next(row[1:] for row in DOMAIN_PROBLEMS if isinstance(exc, row[0]))
    if status == 400 and _passed_a_schema():
        status, slug, title = REFUSED_INPUT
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


def _in_json_parser(exc: BaseException) -> bool:
    """True when ``exc`` was raised inside the JSON decoder (the stdlib's, as webargs calls it)."""
    tb = exc.__traceback__
    while tb is not None:
        code = tb.tb_frame.f_code
        if code.co_name in ("parse_json", "raw_decode") or code.co_filename.endswith(("json/decoder.py",
                                                                                        "json/__init__.py")):
            return True
        tb = tb.tb_next
    return False


def on_recursion_error(exc: RecursionError):
    """A JSON body nested deeper than the parser recurses (``[[[[...]]]]`` 1000 deep) is bad input."""
    if _in_json_parser(exc):
        return input_problem(400, "invalid-input", "Invalid input",
                             [("body", "JSON nested too deeply (arrays and objects within each other)")])
    return on_unexpected_error(exc)


def refuse_large_json():
    """before_request: a JSON body over MAX_JSON_LENGTH is refused (413) before it is read or parsed."""
    limit = current_app.config.get("MAX_JSON_LENGTH", MAX_JSON_LENGTH)
    if request.content_length is not None and request.content_length > limit and request.is_json:
        return input_problem(413, "payload-too-large", "Payload too large",
                             [("body", f"a JSON body may have at most {limit} bytes, this one has "
                                       f"{request.content_length}")])
    return None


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


GENERIC_STATUSES = {
    400: "Invalid input: the request breaks this document (a type, range, length, pattern or unknown field).",
    413: "The body is too large (MAX_JSON_LENGTH for JSON, MAX_CONTENT_LENGTH for uploads).",
    422: "Input refused: a request this document allows but mri3d refuses (fields that go together, a value "
         "the stored data or PROJ rules out, a datum or geometry it cannot trust).",
    503: "Storage unavailable: the database or the image store cannot be read.",
}


def document_error_statuses(spec: dict) -> dict:
    """OpenAPI spec processor: every operation documents the error statuses it can answer (problem+json).

    503 everywhere (every route reads the store); 413 where there is a body; 400 and 422 where there is a
    query parameter or a body (see the module docstring for which is which). Statuses a view documents
    itself keep its own description.
    """
    problem_ref = {"$ref": "#/components/schemas/Problem"}
    for path_item in spec.get("paths", {}).values():
        for method, operation in path_item.items():
            if method not in ("get", "post", "put", "patch", "delete"):
                continue
            responses = operation.setdefault("responses", {})
            has_body = "requestBody" in operation
            if has_body:
                _document_body(operation["requestBody"], spec)
            has_query = any(p.get("in") == "query" for p in operation.get("parameters", []))
            wanted = [503] + ([413] if has_body else []) + ([400, 422] if has_body or has_query else [])
            for status in wanted:
                responses.setdefault(str(status), {"description": GENERIC_STATUSES[status]})
            for status, response in responses.items():
                if str(status)[0] in "45":
                    response.setdefault("content", {MEDIA_TYPE: {"schema": problem_ref}})
    return spec


def _document_body(body: dict, spec: dict) -> None:
    """Every body is required; a multipart part whose schema is an object travels as JSON (its encoding)."""
    body["required"] = True
    for media_type, content in body.get("content", {}).items():
        if not media_type.startswith("multipart/"):
            continue
        schema = content.get("schema", {})
        if "$ref" in schema:
            schema = spec["components"]["schemas"][schema["$ref"].rsplit("/", 1)[-1]]
        for name, prop in schema.get("properties", {}).items():
            if "$ref" in prop or prop.get("type") == "object" or "$ref" in str(prop.get("allOf", "")):
                content.setdefault("encoding", {})[name] = {"contentType": "application/json"}


def register(app) -> None:
    """Route every error of ``app`` through problem+json; strict JSON both ways (see the module docstring)."""
    app.json = StrictJSONProvider(app)
    app.config.setdefault("MAX_JSON_LENGTH", MAX_JSON_LENGTH)
    app.before_request(refuse_large_json)
    app.error_processor(on_http_error)
    app.register_error_handler(Mri3dError, on_domain_error)
    app.register_error_handler(DatabaseError, on_database_error)
    app.register_error_handler(RecursionError, on_recursion_error)
    app.register_error_handler(Exception, on_unexpected_error)
    app.spec_processor(process_spec)


def process_spec(spec: dict) -> dict:
    """APIFlask's one spec processor: problem+json error responses, every error status documented, and the
    either/or rules of the request schemas (``mri3d.api.schemas.add_schema_rules``)."""
    return add_schema_rules(document_error_statuses(problem_content_types(spec)))
