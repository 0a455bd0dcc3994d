"""What the HTTP layer checks before a route runs, as ASGI middleware (so it sees the body
as it streams in, chunked or not, and WebSocket handshakes too):

- **body size**: ``max_body_bytes`` (``max_upload_bytes`` on the upload route), counted as
  the body arrives; a ``Content-Length`` above it is refused before anything is read;
- **Host**: only the names the service answers to (loopback, the bind address, or
  ``trusted_hosts``), so a web page cannot reach it through DNS rebinding;
- **Origin**: a browser request (it carries ``Origin``) only from the service's own origins
  (or ``trusted_origins``), so another site cannot drive the API or the teleop WebSocket.

Refusals are JSON ``{"detail": ...}`` with 413, 400 or 403 (a WebSocket is closed with 1008).
"""

from __future__ import annotations

import json

LOOPBACK = ("127.0.0.1", "localhost", "::1")


def _headers(scope) -> dict[str, str]:
    return {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}


def host_of(value: str) -> str:
    """The host name of a ``Host`` header value (no port; IPv6 without brackets)."""
    if value.startswith("["):
        return value[1 : value.find("]")]
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


class Guards:
    """The ASGI middleware. ``limit_for(path)`` is the body limit of a route; ``hosts``
    the allowed host names (``"*"``: any); ``origins`` the allowed ``Origin`` values (None:
    ``http(s)://`` + an allowed host, any port)."""

    def __init__(self, app, limit_for, hosts: set[str], origins: set[str] | None):
        self.app, self.limit_for, self.hosts, self.origins = app, limit_for, hosts, origins

    def _origin_ok(self, origin: str) -> bool:
        if self.origins is not None:
            return origin in self.origins or "*" in self.origins
        scheme, _, rest = origin.partition("://")
        return scheme in ("http", "https") and ("*" in self.hosts or host_of(rest) in self.hosts)

    async def _refuse(self, scope, send, status: int, detail: str) -> None:
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008, "reason": detail[:120]})
            return
        body = json.dumps({"detail": detail}).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode())]})  # fmt: skip
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        h = _headers(scope)
        host = host_of(h.get("host", ""))
        if "*" not in self.hosts and host not in self.hosts:
            return await self._refuse(scope, send, 400, f"host {host!r} is not served here")
        origin = h.get("origin")
        if origin is not None and origin != "null" and not self._origin_ok(origin):
            return await self._refuse(scope, send, 403, f"origin {origin!r} is not allowed")
        if origin == "null":
            return await self._refuse(scope, send, 403, "origin 'null' is not allowed")
        if scope["type"] == "websocket":
            return await self.app(scope, receive, send)
        limit = self.limit_for(scope["path"])
        length = h.get("content-length", "")
        if length.isdigit() and int(length) > limit:
            return await self._refuse(scope, send, 413, f"request body over {limit} bytes")
        received, started, refused = 0, False, False

        async def counted_receive():
            # over the limit: the 413 goes out now, and the route sees the client leave
            # (whatever it answers to that is dropped)
            nonlocal received, refused
            if refused:
                return {"type": "http.disconnect"}
            msg = await receive()
            if msg["type"] == "http.request":
                received += len(msg.get("body", b""))
                if received > limit:
                    refused = True
                    if not started:
                        await self._refuse(scope, send, 413, f"request body over {limit} bytes")
                    return {"type": "http.disconnect"}
            return msg

        async def tracked_send(msg):
            nonlocal started
            if refused:
                return
            started = started or msg["type"] == "http.response.start"
            await send(msg)

        await self.app(scope, counted_receive, tracked_send)
