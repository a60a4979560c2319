"""Who may call what: bearer tokens checked before every request.

A view that changes the database says so with :func:`requires_role` (by what it does, not by its method:
``POST /measure/point`` is a read). Such a request needs ``Authorization: Bearer <secret>`` of a live token
(``mri3d token create NAME --role editor``) whose role is at least the one named (reader < editor < admin).
Reads are open, unless the app config ``REQUIRE_TOKEN_FOR_READS`` is true: then every ``/api/v1`` request
but the description of the API (the OpenAPI document and Swagger UI) needs a live token of any role.

Answers: 401 problem+json with ``WWW-Authenticate: Bearer`` when the token is missing, malformed, unknown or
revoked; 403 when its role is too low. The check runs in ``before_request`` (so an unauthorised request is
refused before its body is parsed); a view whose need depends on its body (``/resection`` writes only with
``apply``) is checked again, after parsing, by the decorator's wrapper.
"""

from __future__ import annotations

import functools

from flask import current_app, g, request

from mri3d import tokens
from mri3d.api import problems
from mri3d.api.context import get_store

SCHEME = "BearerAuth"
SECURITY_SCHEMES = {SCHEME: {
    "type": "http", "scheme": "bearer",
    "description": "A token from `mri3d token create NAME --role reader|editor|admin`, sent as "
                   "`Authorization: Bearer <secret>`. Writes need an editor (or admin) token; reads need one "
                   "only when the server runs with `--require-token-for-reads`."}}
REQUIRED = SCHEME                    # @bp.doc(security=auth.REQUIRED): the operation always needs a token
OPTIONAL = [{}, {SCHEME: []}]        # @bp.doc(security=auth.OPTIONAL): it needs one for some requests
RESPONSES = {401: "No live token: missing, malformed, unknown or revoked (`WWW-Authenticate: Bearer`).",
             403: "The token's role is too low for this request."}
REALM = 'Bearer realm="mri3d"'


class TokenRefused(Exception):
    """A request without the token it needs: ``status`` 401 or 403, ``error`` the RFC 6750 error code."""

    def __init__(self, status: int, detail: str, error: str | None = None):
        self.status, self.detail, self.error = status, detail, error
        super().__init__(detail)


def requires_role(role: str, when=None):
    """Mark a view as needing a live token of at least ``role``; with ``when(**view_kwargs) -> bool`` only for
    the requests for which it is true (checked after the input is parsed). Place it directly above the view
    function, below ``@bp.input``."""
    tokens.check_role(role)

    def decorator(view):
        @functools.wraps(view)
        def wrapper(*args, **kwargs):
            if when is not None and when(**kwargs):
                demand(role)
            return view(*args, **kwargs)

        wrapper.mri3d_role = (role, when is None)  # copied up to the registered view by functools.wraps
        return wrapper

    return decorator


def token_name() -> str | None:
    """The name of this request's (checked) token, or None."""
    token = g.get("token")
    return token["name"] if token else None


def presented_token() -> dict:
    """The live token this request carries (cached on ``flask.g``); TokenRefused (401) if there is none."""
    if g.get("token"):
        return g.token
    header = request.headers.get("Authorization", "")
    if not header:
        raise TokenRefused(401, "this request needs a token: send 'Authorization: Bearer <token>' "
                                "(create one with: mri3d token create NAME --role editor)")
    scheme, _, secret = header.strip().partition(" ")
    if scheme.lower() != "bearer" or not secret.strip():
        raise TokenRefused(401, "the Authorization header must be 'Bearer <token>'", "invalid_request")
    token = tokens.authenticate(get_store(), secret.strip())
    if token is None:
        raise TokenRefused(401, "the token is unknown or revoked", "invalid_token")
    g.token = token
    return token


def demand(role: str) -> dict:
    """This request's live token, if its role is at least ``role``; TokenRefused (401, 403) otherwise."""
    token = presented_token()
    if not tokens.role_allows(token["role"], role):
        raise TokenRefused(403, f"token {token['name']!r} has the role {token['role']}; this request needs "
                                f"{role} or higher", "insufficient_scope")
    return token


def open_to_everyone(app, path: str) -> bool:
    """Paths that need no token even when reads are closed: everything outside /api/v1 and /stac (the measuring
    page's files) and the description of the API (OpenAPI document, Swagger UI and its files)."""
    if not (path.startswith("/api/v1/") or path == "/stac" or path.startswith("/stac/")):
        return True
    described = [p for p in (getattr(app, "spec_path", None), getattr(app, "docs_path", None)) if p]
    return any(path == p or path.startswith(p.rstrip("/") + "/") for p in described)


def check_request() -> None:
    """``before_request``: a view marked :func:`requires_role` without condition needs its role now; with
    ``REQUIRE_TOKEN_FOR_READS`` every other /api/v1 request needs a live token. Unknown routes pass (404)."""
    view = current_app.view_functions.get(request.endpoint) if request.endpoint else None
    if view is None or request.method == "OPTIONS":
        return
    role, unconditional = getattr(view, "mri3d_role", (None, False))
    if role and unconditional:
        demand(role)
    elif current_app.config.get("REQUIRE_TOKEN_FOR_READS") and not open_to_everyone(current_app, request.path):
        demand("reader")


def on_token_refused(exc: TokenRefused):
    challenge = REALM + (f', error="{exc.error}"' if exc.error else "")
    slug, title = ("unauthorized", "Token required") if exc.status == 401 else ("forbidden", "Role too low")
    return problems.problem(exc.status, exc.detail, problems.TYPE_PREFIX + slug, title,
                            headers={"WWW-Authenticate": challenge})


def declare_closed_reads(app, spec: dict) -> dict:
    """With ``REQUIRE_TOKEN_FOR_READS``, every operation of ``app``'s OpenAPI document needs the bearer token."""
    if not app.config.get("REQUIRE_TOKEN_FOR_READS"):
        return spec
    for path, item in spec.get("paths", {}).items():
        if open_to_everyone(app, path):
            continue
        for operation in item.values():
            if not isinstance(operation, dict) or "responses" not in operation:
                continue
            operation["security"] = [s for s in operation.get("security", []) if s] or [{SCHEME: []}]
            operation["responses"].setdefault("401", {
                "description": RESPONSES[401],
                "content": {problems.MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}}})
    return spec


def register(app) -> None:
    """Check tokens before every request of ``app`` and declare the bearer scheme in its OpenAPI document."""
    app.config.setdefault("REQUIRE_TOKEN_FOR_READS", False)
    app.config["SECURITY_SCHEMES"] = {**(app.config.get("SECURITY_SCHEMES") or {}), **SECURITY_SCHEMES}
    app.before_request(check_request)
    app.register_error_handler(TokenRefused, on_token_refused)
    earlier = app.spec_callback  # APIFlask keeps one spec processor: run the one registered before (problems)

    def process_spec(spec: dict) -> dict:
        return declare_closed_reads(app, earlier(spec) if earlier else spec)

    app.spec_processor(process_spec)
