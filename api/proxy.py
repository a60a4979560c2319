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

import ipaddress

from werkzeug.middleware.proxy_fix import ProxyFix

FORWARDED = ("HTTP_X_FORWARDED_FOR", "HTTP_X_FORWARDED_PROTO", "HTTP_X_FORWARDED_HOST", "HTTP_X_FORWARDED_PORT",
             "HTTP_X_FORWARDED_PREFIX")


class TrustedProxyFix:
    """WSGI middleware: ProxyFix for requests from ``allow_ips`` (comma-separated addresses or networks such as
    ``10.0.0.0/8``; ``*``: any peer); a malformed entry is a ValueError when the app is made."""

    def __init__(self, app, hops: int, allow_ips: str):
        self.app = app
        self.fixed = ProxyFix(app, x_for=hops, x_proto=hops, x_host=hops, x_port=hops, x_prefix=hops)
        entries = [ip.strip() for ip in str(allow_ips).split(",") if ip.strip()]
        self.any = "*" in entries
        self.networks = [ipaddress.ip_network(e, strict=False) for e in entries if e != "*"]

    def trusted(self, peer: str | None) -> bool:
        """Whether ``peer`` (REMOTE_ADDR) is one of the allowed addresses or networks (an IPv4-mapped IPv6 peer
        counts as its IPv4 address)."""
        if self.any:
            return True
        try:
            address = ipaddress.ip_address((peer or "").split("%", 1)[0])
        except ValueError:
            return False
        if getattr(address, "ipv4_mapped", None) is not None:
            address = address.ipv4_mapped
        return any(address.version == net.version and address in net for net in self.networks)

    def __call__(self, environ, start_response):
        if self.trusted(environ.get("REMOTE_ADDR")):
            return self.fixed(environ, start_response)
        for key in FORWARDED:
            environ.pop(key, None)
        return self.app(environ, start_response)
