"""Bounds on what a request may carry: the body size (an ASGI middleware) and bounded value types.

The body limit acts before FastAPI parses anything: a ``Content-Length`` over the limit is
answered 413 at once, without reading the body; a body without one (chunked) is counted as
it arrives and answered 413 as soon as it passes the limit. Either way the application never
sees the request, so a huge body costs the server at most the limit in memory.
"""

from __future__ import annotations

import json
from typing import Annotated

from fastapi import Path, Query

INT64_MAX = 2**63 - 1
"""The largest integer SQLite's INTEGER stores."""
MAX_SEED = 2**31 - 1
"""Seeds stay far below int64: a campaign derives each trial's seed by adding up to ~10^6."""
MAX_BODY_BYTES = 1024 * 1024
"""Default request body limit (1 MiB): the largest real body (a campaign of many poses) is ~100 kB."""

IdPath = Annotated[int, Path(ge=1, le=INT64_MAX, description="database id")]
IdQuery = Annotated[int | None, Query(ge=1, le=INT64_MAX, description="database id")]
NamePath = Annotated[str, Path(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")]
SeedQuery = Annotated[int, Query(ge=0, le=MAX_SEED)]
PcaComponentsQuery = Annotated[int, Query(ge=1, le=16)]


def _too_large_body(limit_bytes: int) -> bytes:
    return json.dumps({"detail": f"request body larger than {limit_bytes} bytes"}).encode()


class BodySizeLimit:
    """ASGI middleware: HTTP request bodies over ``max_body_bytes`` are answered 413 before the app runs."""

    def __init__(self, app, max_body_bytes: int = MAX_BODY_BYTES):
        self.app = app
        self.max_body_bytes = int(max_body_bytes)

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = _content_length(scope)
        if declared is not None and declared > self.max_body_bytes:
            await self._refuse(send)
            return
        body = await self._read_bounded(receive)
        if body is None:
            await self._refuse(send)
            return
        await self.app(scope, _replay(body, receive), send)

    async def _read_bounded(self, receive) -> bytes | None:
        """The whole body, or None once it passes the limit (the rest is left unread)."""
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return b"".join(chunks)
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_body_bytes:
                return None
            chunks.append(chunk)
            if not message.get("more_body", False):
                return b"".join(chunks)

    async def _refuse(self, send) -> None:
        body = _too_large_body(self.max_body_bytes)
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


def _content_length(scope) -> int | None:
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None


def _replay(body: bytes, receive):
    """A ``receive`` that hands the app the buffered body once, then the client's later messages."""
    sent = False

    async def replayed():
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replayed
