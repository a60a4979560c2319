"""X-Forwarded-* headers trusted from the reverse proxy only.

Behind nginx (or any proxy) the client's address, scheme, host and path prefix
arrive in ``X-Forwarded-For``, ``-Proto``, ``-Host``, ``-Port`` and ``-Prefix``.
Werkzeug's ``ProxyFix`` applies them; this wrapper applies it only to requests
whose peer (``REMOTE_ADDR``) is one of the trusted proxy addresses and strips
the headers from every other request, so a client that reaches the port
directly cannot claim another host or scheme. ``hops``: how many proxies in
front of the server each append to the headers (usually 1).
"""

from __future__ import annotations

from werkzeug.middleware.proxy_fix import ProxyFix

FORWARDED = ("HTTP_X_FORWARDED_FOR", "HTTP_X_FORWARDED_PROTO", "HTTP_X_FORWARDED_HOST", "HTTP_X_FORWARDED_PORT",
             "HTTP_X_FORWARDED_PREFIX")


class TrustedProxyFix:
    """WSGI middleware: ProxyFix for requests from ``allow_ips`` (comma-separated; ``*``: any peer)."""

    def __init__(self, app, hops: int, allow_ips: str):
        self.app = app
        self.fixed = ProxyFix(app, x_for=hops, x_proto=hops, x_host=hops, x_port=hops, x_prefix=hops)
        self.allow = {ip.strip() for ip in str(allow_ips).split(",") if ip.strip()}

    def __call__(self, environ, start_response):
        if "*" in self.allow or environ.get("REMOTE_ADDR") in self.allow:
            return self.fixed(environ, start_response)
        for key in FORWARDED:
            environ.pop(key, None)
        return self.app(environ, start_response)
