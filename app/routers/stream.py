"""Live data: sensor images and robot state over WebSocket, activity / job progress as server-sent events."""

from __future__ import annotations

import asyncio
import json

from fastapi import APIRouter, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import StreamingResponse

from tactilab.app.services import JobsDep, RuntimeDep
from tactilab.backend.views.live_sources import SENSOR_NAMES

router = APIRouter(prefix="/api/stream", tags=["stream"])
MAX_FPS = 30.0
STATE_HZ = 20.0


@router.websocket("/sensors/{sensor}")
async def sensor_stream(websocket: WebSocket, sensor: str, runtime: RuntimeDep) -> None:
    """Binary JPEG messages of ``sensor``'s newest frame, each frame once, at most 30 per second.

    The latest frame wins: a slow client skips frames instead of queueing them.
    """
    if sensor not in SENSOR_NAMES:
        await websocket.close(code=4404, reason=f"unknown sensor {sensor!r}")
        return
    await websocket.accept()
    last_key = None
    try:
        while True:
            live = runtime.live
            frame = live.frame(sensor) if live is not None else None
            if frame is not None and (id(live), frame[0]) != last_key:
                last_key = (id(live), frame[0])
                await websocket.send_bytes(frame[1])
            await asyncio.sleep(1.0 / MAX_FPS)
    except (WebSocketDisconnect, RuntimeError):
        return


@router.websocket("/state")
async def state_stream(websocket: WebSocket, runtime: RuntimeDep) -> None:
    """JSON robot state + activity + e-stop, 20 times a second."""
    await websocket.accept()
    try:
        while True:
            await websocket.send_text(json.dumps(runtime.status()))
            await asyncio.sleep(1.0 / STATE_HZ)
    except (WebSocketDisconnect, RuntimeError):
        return


@router.get(
    "/events",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}, "description": "an endless event stream"}},
)
async def events(request: Request, runtime: RuntimeDep, jobs: JobsDep) -> StreamingResponse:
    """Server-sent events: ``activity`` (what runs, its progress, the e-stop) and ``jobs`` (training progress)."""

    async def gen():
        last: dict[str, str] = {}
        ticks = 0
        while not await request.is_disconnected():
            status = runtime.status()
            payloads = {"activity": {"activity": status["activity"], "estop": status["estop"]}}
            if ticks % 4 == 0:
                payloads["jobs"] = [
                    {"id": j["id"], "status": j["status"], "export": j["export"], "policy_id": j["policy_id"]}
                    for j in await asyncio.to_thread(jobs.list)
                ]
            for name, payload in payloads.items():
                text = json.dumps(payload, default=str)
                if last.get(name) != text:
                    last[name] = text
                    yield f"event: {name}\ndata: {text}\n\n"
            ticks += 1
            await asyncio.sleep(0.25)

    return StreamingResponse(gen(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"})
