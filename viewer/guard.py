"""Only the viewer's own page may use the viewer: Host, Origin and a per-run token.

viser 1.1 serves its page and its websocket on one port with no check at all, so any web page
the user visits could open ``ws://127.0.0.1:8080`` and drive the viewer (or read the scene),
and a DNS-rebinding page could fetch it under a foreign host name. The guard checks every
HTTP request and websocket handshake before viser sees it:

* **Host** (DNS rebinding): must name the bound host (for a loopback bind, any of
  ``127.0.0.1`` / ``localhost`` / ``[::1]``) and the bound port. A wildcard bind
  (``--host 0.0.0.0``) accepts any host name and relies on the token.
* **Origin** (cross-site websockets): absent (non-browser clients) or ``http(s)://`` + the
  request's own Host (the viewer's page), else 403.
* **Token**: ``secrets.token_urlsafe`` per run. The URL printed at start-up carries
  ``?token=...``; the page request with the right token gets it back as an HttpOnly,
  SameSite=Strict cookie named after the port (cookies are shared by all ports of a host).
  viser's client opens its websocket at the page's URL *without* the query string, so the
  websocket proves itself by that cookie (a browser) or by ``?token=`` in its own URL (the
  headless client, tools). Anything else gets 403.

Hook: viser builds its server inside a closure (``WebsockServer._background_worker`` calls
``websockets.asyncio.server.serve(..., process_request=viser_http_server)``) and has no
public hook, so :func:`guarded` swaps ``websockets.asyncio.server.serve`` for a wrapper while
``viser.ViserServer()`` binds (the bind happens inside the constructor), composing the guard
before viser's own ``process_request``. If viser stops calling it that way the guard is not
installed and :func:`guarded` raises instead of serving unguarded (pinned by
tests/viewer/test_app.py::test_foreign_origin_and_missing_token_are_refused).
"""

from __future__ import annotations

import contextlib
import hmac
import http
import http.cookies
import ipaddress
import secrets
import threading
from urllib.parse import parse_qs, urlsplit

LOOPBACK_NAMES = frozenset({"127.0.0.1", "localhost", "::1"})
WILDCARD_HOSTS = frozenset({"0.0.0.0", "::", ""})
_PATCH_LOCK = threading.Lock()


def _is_loopback(host: str) -> bool:
    if host.lower() in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _split_host(value: str) -> tuple[str, int | None] | None:
    """``host[:port]`` / ``[v6]:port`` -> (lower-case host without brackets, port or None)."""
    value = value.strip()
    if not value:
        return None
    try:
        u = urlsplit(f"//{value}")
        port = u.port
    except ValueError:
        return None
    if u.hostname is None or u.username is not None or u.path not in ("", "/"):
        return None
    return u.hostname.lower(), port


class ConnectionGuard:
    """Decides, per HTTP request / websocket handshake, whether it comes from the viewer's page."""

    def __init__(self, host: str, token: str | None = None) -> None:
        self.host = host
        self.token = token or secrets.token_urlsafe(24)
        self.port: int | None = None  # set once bound
        self.installed = False
        self.refused = 0
        self.last_refusal = ""
        h = host.strip("[]").lower()
        if h in WILDCARD_HOSTS:
            self.allowed_hosts: frozenset[str] | None = None  # any name: the token decides
        elif _is_loopback(h):
            self.allowed_hosts = LOOPBACK_NAMES | {h}
        else:
            self.allowed_hosts = frozenset({h})

    @property
    def cookie_name(self) -> str:
        return f"pih_token_{self.port}"

    # ------------------------------------------------------------------ checks

    def _host_ok(self, name: str, port: int | None) -> bool:
        if self.port is None:
            return False
        if (port or 80) != self.port:
            return False
        return self.allowed_hosts is None or name in self.allowed_hosts

    def _origin_ok(self, origin: str, host: tuple[str, int | None]) -> bool:
        try:
            u = urlsplit(origin)
            o_port = u.port or {"http": 80, "https": 443}.get(u.scheme)
        except ValueError:
            return False
        if u.scheme not in ("http", "https") or not u.hostname:
            return False
        name = u.hostname.lower()
        if o_port != self.port:
            return False
        if self.allowed_hosts is not None:
            return name in self.allowed_hosts
        return name == host[0]  # wildcard bind: the page must come from the host it talks to

    def _token_of(self, request) -> tuple[str | None, bool]:
        """(token presented, whether it came in the query string)."""
        q = parse_qs(urlsplit(request.path).query).get("token")
        if q:
            return q[0], True
        for raw in request.headers.get_all("Cookie"):
            c = http.cookies.SimpleCookie()
            try:
                c.load(raw)
            except http.cookies.CookieError:
                continue
            if self.cookie_name in c:
                return c[self.cookie_name].value, False
        return None, False

    def refusal(self, request) -> str | None:
        """Why ``request`` is refused, or None if it may pass."""
        hosts = request.headers.get_all("Host")
        host = _split_host(hosts[0]) if len(hosts) == 1 else None
        if host is None or not self._host_ok(*host):
            return "unexpected Host header"
        origins = request.headers.get_all("Origin")
        if len(origins) > 1 or (origins and not self._origin_ok(origins[0], host)):
            return "foreign Origin"
        token, _ = self._token_of(request)
        if token is None or not hmac.compare_digest(token.encode(), self.token.encode()):
            return "missing or wrong token"
        return None

    def process_request(self, connection, request, inner=None):
        """websockets ``process_request``: refuse with 403, else defer to viser's (``inner``)."""
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        why = self.refusal(request)
        if why is not None:
            self.refused += 1
            self.last_refusal = why
            body = (
                f"PiH viewer: refused ({why}). Open the URL printed at start-up (it carries ?token=...).\n"
            ).encode()
            return Response(
                http.HTTPStatus.FORBIDDEN,
                "Forbidden",
                Headers({"Content-Type": "text/plain; charset=utf-8", "Content-Length": str(len(body))}),
                body,
            )
        response = inner(connection, request) if inner is not None else None
        _, from_query = self._token_of(request)
        if response is not None and from_query:
            # The page, opened with ?token=: hand the token to its websocket as a cookie.
            response.headers["Set-Cookie"] = f"{self.cookie_name}={self.token}; Path=/; HttpOnly; SameSite=Strict"
        if response is not None:
            response.headers["Cache-Control"] = "no-store"
            response.headers["Referrer-Policy"] = "no-referrer"  # the token is in the page URL
        return response


@contextlib.contextmanager
def guarded(guard: ConnectionGuard):
    """Within this block, the websocket server viser creates is wrapped by ``guard``.

    Wrap only ``viser.ViserServer(...)`` (which binds before it returns) with it.
    """
    import websockets.asyncio.server as ws_server

    with _PATCH_LOCK:
        original = ws_server.serve

        def serve(handler, *args, process_request=None, **kwargs):
            if "WebsockServer._background_worker" not in getattr(handler, "__qualname__", ""):
                return original(handler, *args, process_request=process_request, **kwargs)
            guard.installed = True

            def check(connection, request):
                return guard.process_request(connection, request, process_request)

            return original(handler, *args, process_request=check, **kwargs)

        ws_server.serve = serve  # type: ignore[misc, assignment]  # patched for the duration of the block
        try:
            yield guard
        finally:
            ws_server.serve = original  # type: ignore[misc]
    if not guard.installed:
        raise RuntimeError(
            "viewer: could not install the connection guard on viser's server "
            "(viser changed how it starts websockets); refusing to serve unguarded"
        )
