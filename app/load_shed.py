"""Overload answered, not queued: beyond ``max_in_flight`` requests at once the API replies 503.

A request over the limit gets ``503`` with ``Retry-After`` at once instead of waiting seconds
behind the others (a client can retry; a queue only makes everyone late). Long-lived
streams (WebSockets, server-sent events under ``/api/stream``) are not counted, and the
e-stop never reaches this middleware (``app/stop_path.py`` answers it further out).
"""

from __future__ import annotations

STREAM_PREFIX = "/api/stream"
RETRY_AFTER_S = 1
_BODY = b'{"detail": "the server is at capacity; retry shortly"}'


class LoadShedMiddleware:
    """Counts the HTTP requests being served; sheds the ones beyond ``max_in_flight``."""

    def __init__(self, app, max_in_flight: int = 32):
        self.app = app
        self.max_in_flight = max_in_flight
        self.in_flight = 0
        self.shed = 0
        """Requests answered 503 since start (read by tests and benches)."""

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["path"].startswith(STREAM_PREFIX):
            await self.app(scope, receive, send)
            return
        if self.in_flight >= self.max_in_flight:
            self.shed += 1
            await send(
                {
                    "type": "http.response.start",
                    "status": 503,
                    "headers": [
                        (b"content-type", b"application/json"),
                        (b"retry-after", str(RETRY_AFTER_S).encode()),
                        (b"content-length", str(len(_BODY)).encode()),
                    ],
                }
            )
            await send({"type": "http.response.body", "body": _BODY})
            return
        self.in_flight += 1  # one event loop: no lock needed
        try:
            await self.app(scope, receive, send)
        finally:
            self.in_flight -= 1
