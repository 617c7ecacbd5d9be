"""What every answer says about itself, and which requests are refused at the door.

Pure ASGI middleware (cheaper than the decorator kind on a warm plan's path):

- :class:`EdgeHeaders` gives every answer ``X-Content-Type-Options: nosniff`` and a
  ``Cache-Control``: with API keys configured, ``private, no-store`` and
  ``Vary: Authorization`` (an answer for one key must never be served to another by a
  shared cache); open, ``no-cache`` (stored copies are revalidated: the ETag still works).
  The packaged docs assets are immutable for a release and may be cached for a day.
- :class:`TrustedHosts` answers 400 to a ``Host`` outside ``CROWDPATH_TRUSTED_HOSTS``.
- :class:`CrossSiteWrites` refuses, in open mode, writes that a browser sends from another
  site without asking (a form or a ``text/plain`` fetch needs no CORS preflight): with no
  key to prove intent, the request's ``Origin`` (or ``Sec-Fetch-Site``) is all there is.
"""

from __future__ import annotations

from urllib.parse import urlsplit

from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.problems import problem_body, problem_response

#: Where the docs' scripts and styles are served from (see service.routes.docs).
DOCS_ASSETS_PATH = "/docs-assets"

#: Probes that answer whatever the Host: load balancers and container health checks probe
#: by address, and these reveal nothing about any tenant.
PROBE_PATHS = frozenset({"/healthz", "/readyz"})

SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})

DEFAULT_PORTS = {"http": "80", "https": "443"}


class EdgeHeaders:
    """Add ``X-Content-Type-Options`` and ``Cache-Control`` (and ``Vary: Authorization``
    when keys are configured) to every answer, errors and refusals included."""

    def __init__(self, app: ASGIApp, authenticated: bool) -> None:
        self.app, self.authenticated = app, authenticated
        self.cache_control = b"private, no-store" if authenticated else b"no-cache"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        assets = scope.get("path", "").startswith(DOCS_ASSETS_PATH + "/")

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                # With keys, no route may make a tenant's answer cacheable by others.
                keep_own = assets or not self.authenticated
                headers = [(k, v) for k, v in message.get("headers", [])
                           if k.lower() != b"x-content-type-options"
                           and (k.lower() != b"cache-control" or keep_own)]
                headers.append((b"x-content-type-options", b"nosniff"))
                if all(k.lower() != b"cache-control" for k, _ in headers):
                    headers.append((b"cache-control", b"public, max-age=86400" if assets
                                    else self.cache_control))
                if self.authenticated:
                    headers = _add_vary(headers, b"Authorization")
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)


def _add_vary(headers: list[tuple[bytes, bytes]], name: bytes) -> list[tuple[bytes, bytes]]:
    """``headers`` with ``name`` in their Vary (merged into an existing one)."""
    for i, (key, value) in enumerate(headers):
        if key.lower() == b"vary":
            listed = {part.strip().lower() for part in value.split(b",")}
            if name.lower() not in listed and b"*" not in listed:
                headers[i] = (key, value + b", " + name)
            return headers
    headers.append((b"vary", name))
    return headers


def host_matches(host: str, patterns: list[str]) -> bool:
    """Whether a Host header value (port ignored) matches a trusted-hosts pattern: exact,
    ``*.example.com`` for its subdomains, or ``*`` for any host."""
    name = _hostname(host)
    for pattern in patterns:
        if pattern == "*" or name == pattern:
            return True
        if pattern.startswith("*.") and name.endswith(pattern[1:]):
            return True
    return False


def _hostname(host: str) -> str:
    """The host part of a Host header value, lower-case, without port (IPv6 kept bracketed)."""
    host = host.strip().lower()
    if host.startswith("["):
        return host.split("]", 1)[0] + "]"
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


class TrustedHosts:
    """Answer 400 to requests whose Host is not trusted (every host is, by default)."""

    def __init__(self, app: ASGIApp, patterns: list[str]) -> None:
        self.app, self.patterns = app, patterns
        self.any_host = "*" in patterns

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if (scope["type"] != "http" or self.any_host or scope.get("path") in PROBE_PATHS
                or host_matches(Headers(scope=scope).get("host", ""), self.patterns)):
            return await self.app(scope, receive, send)
        body = problem_body(400, "untrusted_host", "Untrusted host",
                            "the Host header names a host this service does not answer for; "
                            "use one of the service's configured names",
                            instance=scope.get("path"))
        await problem_response(400, body)(scope, receive, send)


def same_origin(origin: str, host: str) -> bool:
    """Whether an ``Origin`` header value names the site of the ``Host`` the request was
    sent to (host and port compared; default ports are implied; the scheme is not compared,
    since TLS may end at a proxy in front)."""
    parts = urlsplit(origin.strip())
    if parts.scheme not in DEFAULT_PORTS or not parts.hostname:
        return False  # e.g. "null" (sandboxed frames, file:// pages)
    origin_port = str(parts.port) if parts.port else DEFAULT_PORTS[parts.scheme]
    host = host.strip().lower()
    name = _hostname(host)
    explicit = host[len(name) + 1:] if len(host) > len(name) + 1 else ""
    host_port = explicit or DEFAULT_PORTS[parts.scheme]
    origin_name = parts.hostname if ":" not in parts.hostname else f"[{parts.hostname}]"
    return origin_name == name and origin_port == host_port


class CrossSiteWrites:
    """In open mode, refuse (403) a write whose ``Origin`` is another site, or whose
    ``Sec-Fetch-Site`` says cross-site: a browser sends a form or a ``text/plain`` POST
    from any page without a preflight, and without keys nothing else proves the user meant
    it. Non-browser clients send no Origin and pass; so does every read."""

    def __init__(self, app: ASGIApp, enabled: bool) -> None:
        self.app, self.enabled = app, enabled

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if not self.enabled or scope["type"] != "http" or scope["method"] in SAFE_METHODS:
            return await self.app(scope, receive, send)
        headers = Headers(scope=scope)
        origin = headers.get("origin")
        fetch_site = headers.get("sec-fetch-site", "").lower()
        cross = fetch_site in ("cross-site", "same-site") or (
            origin is not None and not same_origin(origin, headers.get("host", "")))
        if not cross:
            return await self.app(scope, receive, send)
        body = problem_body(403, "cross_site_request", "Cross-site request refused",
                            "this service runs without API keys, so it refuses writes sent "
                            "by a page of another site; send the request from the service's "
                            "own origin or without a browser, or configure CROWDPATH_API_KEYS",
                            instance=scope.get("path"))
        await problem_response(403, body)(scope, receive, send)
