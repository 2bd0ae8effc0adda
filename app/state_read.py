"""The hottest read, ``GET /api/robot/state``, answered by a pure ASGI middleware.

The pages poll it and an overloaded client floods it. Through FastAPI (routing, dependency
injection, response validation) one read cost ~1.5 ms of the event loop on a 2-core
machine; a flood of 64 connections then kept every loop iteration busy for ~100 ms, and an
e-stop arriving meanwhile waited for it. Answered here it is memory reads and one
``json.dumps``. The route in ``routers/robot.py`` documents the call and serves apps built
without this middleware.
"""

from __future__ import annotations

import json

STATE_PATH = "/api/robot/state"


class StateReadMiddleware:
    """Serves ``GET /api/robot/state`` from :meth:`CellSupervisor.status`; everything else passes on."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and scope["path"] == STATE_PATH and scope["method"] == "GET":
            status = scope["app"].state.services.runtime.status()
            # The same encoding as FastAPI's JSON responses (no NaN / inf, compact).
            body = json.dumps(status, ensure_ascii=False, allow_nan=False, separators=(",", ":"), default=float).encode()
            await send(
                {
                    "type": "http.response.start",
                    "status": 200,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())],
                }
            )
            await send({"type": "http.response.body", "body": body})
            return
        await self.app(scope, receive, send)
