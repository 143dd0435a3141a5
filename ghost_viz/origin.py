"""The websocket's Origin allowlist: a page on another site must not drive the app (cross-site WebSocket hijacking).

Binding loopback does not stop a page the user visits in the same browser from opening
``ws://127.0.0.1:8080``; the browser does, however, tell the server which page asked, in the handshake's
``Origin`` header. A handshake whose Origin is not the app's own address (or one added with
``--allow-origin``) is refused with 403 before viser sees it. The Host header is checked as well, so a
DNS-rebinding page (evil.example resolved to 127.0.0.1, hence same-origin to the browser) is refused too.

A handshake without an Origin comes from a program, not from a web page (browsers always send one on
websockets), and such a program can reach the port anyway: it is let through.

viser builds its ``websockets`` server internally and offers no hook for the handshake, so
``guard_handshakes`` wraps ``websockets.asyncio.server.serve`` while a ``ViserServer`` is being
constructed and adds a ``process_request`` check in front of viser's own.
"""

from __future__ import annotations

import contextlib
import http
import logging
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from urllib.parse import urlsplit

log = logging.getLogger(__name__)

LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")
_PATCHING = threading.Lock()  # two servers built at once must not undo each other's wrapper


def normalise_origin(origin: str) -> str:
    """``scheme://host[:port]`` in lower case without a trailing slash; ValueError when it is not one."""
    parts = urlsplit(origin.strip().lower())
    if parts.scheme not in ("http", "https") or not parts.hostname or parts.path not in ("", "/") or parts.query:
        raise ValueError(f"{origin!r} is not an origin (expected scheme://host[:port], e.g. http://myhost:8080)")
    return f"{parts.scheme}://{parts.netloc}"


@dataclass(frozen=True)
class OriginPolicy:
    """Which pages may open the websocket: the app's own address on ``port`` and the ``extra`` origins."""

    host: str = "127.0.0.1"
    extra: tuple[str, ...] = ()

    @classmethod
    def with_extra(cls, host: str, origins: Iterable[str]) -> OriginPolicy:
        return cls(host, tuple(normalise_origin(o) for o in origins))

    def own_hosts(self, port: int) -> set[str]:
        """host:port values by which the app is its own origin: loopback names, and the bound host."""
        names = set(LOOPBACK_NAMES)
        if self.host not in ("0.0.0.0", "::", ""):
            names.add(f"[{self.host}]" if ":" in self.host else self.host)
        return {f"{name}:{port}" for name in names}

    def allows(self, origin: str | None, host_header: str | None, port: int) -> bool:
        if origin is None:
            return True  # not a browser page (see the module docstring)
        try:
            origin = normalise_origin(origin)
        except ValueError:
            return False  # "null" (sandboxed frames, file://) and anything malformed
        if origin in self.extra:
            return True
        own = self.own_hosts(port)
        host_ok = host_header is None or host_header.lower() in own
        return host_ok and urlsplit(origin).netloc in own and origin.startswith("http://")


def _is_websocket(request) -> bool:
    return request.headers.get("Upgrade", "").lower() == "websocket"


@contextlib.contextmanager
def guard_handshakes(policy: OriginPolicy) -> Iterator[None]:
    """Within this block, websocket servers that get started refuse handshakes that ``policy`` does not allow."""
    import websockets.asyncio.server as ws_server

    serve = None  # the original, read under the lock

    def guarded_serve(handler, *args, process_request=None, **kwargs):
        def check(connection, request):
            if _is_websocket(request):
                origins, hosts = request.headers.get_all("Origin"), request.headers.get_all("Host")
                origin, host = (origins or [None])[0], (hosts or [None])[0]
                if len(origins) > 1 or len(hosts) > 1 or not policy.allows(origin, host, connection.local_address[1]):
                    log.warning(
                        "refused a websocket from Origin %r (Host %r): not in the allowlist; "
                        "add it with --allow-origin",
                        origin,
                        host,
                    )
                    return connection.respond(
                        http.HTTPStatus.FORBIDDEN,
                        "Origin not allowed: start ghost-viz with --allow-origin for this page's origin\n",
                    )
            return process_request(connection, request) if process_request is not None else None

        return serve(handler, *args, process_request=check, **kwargs)

    with _PATCHING:
        serve = ws_server.serve
        ws_server.serve = guarded_serve
        try:
            yield
        finally:
            ws_server.serve = serve
