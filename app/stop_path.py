"""The e-stop path: ``POST /api/robot/estop`` answered by a pure ASGI middleware, outermost.

Nothing that can be slow stands between the request and the latch: no routing, no
dependency injection, no thread-pool hop (the pool may be full of slow reads), no body
(an e-stop carries none; whatever a client sends is never read), no database, no load
shedding. The operator token is checked from the headers alone. The latch itself is
:meth:`CellSupervisor.latch`: memory and one small in-place write; the running activity is ended
afterwards on a thread of its own.

The route of the same path in ``routers/robot.py`` documents the call in the OpenAPI schema
and serves apps built without this middleware; with it installed it is never reached.
"""

from __future__ import annotations

import json
import secrets

ESTOP_PATH = "/api/robot/estop"


def _bearer_token(scope) -> str | None:
    for name, value in scope.get("headers", ()):
        if name == b"authorization":
            scheme, _, token = value.decode("latin-1").partition(" ")
            return token.strip() if scheme.lower() == "bearer" else None
    return None


async def _reply(send, status: int, payload: dict, extra_headers: tuple = ()) -> None:
    body = json.dumps(payload, default=float).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()), *extra_headers]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


class StopPathMiddleware:
    """Answers the e-stop before anything else in the app sees it; every other request passes on."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and scope["path"] == ESTOP_PATH and scope["method"] == "POST":
            await self._estop(scope, send)
            return
        await self.app(scope, receive, send)

    async def _estop(self, scope, send) -> None:
        app = scope["app"]
        token = _bearer_token(scope)
        if token is None or not secrets.compare_digest(token.encode(), app.state.operator_token.encode()):
            await _reply(
                send,
                401,
                {"detail": "operator token required: Authorization: Bearer <token>"},
                ((b"www-authenticate", b"Bearer"),),
            )
            return
        runtime = app.state.services.runtime
        activity = runtime.latch("operator e-stop")
        await _reply(send, 200, runtime.status())
        runtime.end_activity_soon(activity)
