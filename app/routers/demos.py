"""Demos: record (start / stop / discard), list, and replay an episode's frames."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Depends, Query, Response

from tactilab.backend.demos.service import DemoService
from tactilab.backend.views.live_sources import encode_jpeg
from tactilab.backend.demos.recorder import DemoRequest
from tactilab.policy.episodes.writer import EpisodeReader
from tactilab.app.schemas import Accepted, DemoStart, DemoStop
from tactilab.app.security import require_operator
from tactilab.app.services import get_demos, get_services

router = APIRouter(prefix="/api/demos", tags=["demos"])
REPLAY_RATE_HZ = 30.0


@router.get("")
def list_demos(dataset: str | None = None, demos: DemoService = Depends(get_demos)) -> list[dict]:
    return [d.as_dict() for d in demos.list(dataset)]


@router.get("/active")
def active_recording(demos: DemoService = Depends(get_demos)) -> dict:
    return {"active": demos.active}


@router.post("", status_code=202, response_model=Accepted, dependencies=[Depends(require_operator)])
def start_recording(body: DemoStart, demos: DemoService = Depends(get_demos)) -> Accepted:
    """Record one demonstration at the labelled pose: the simulator's expert performs it, or, on
    hardware, the robot goes into teaching mode and the operator guides it until stop."""
    demo_id = demos.start(DemoRequest(body.dataset, body.coverage_mm, body.angle_deg, body.seed, body.note))
    return Accepted(id=demo_id, status="recording")


@router.post("/stop", dependencies=[Depends(require_operator)])
def stop_recording(body: DemoStop | None = None, demos: DemoService = Depends(get_demos)) -> dict:
    """End the recording (kept); on hardware ``outcome`` is the operator's label of the demonstration."""
    return demos.stop(body.outcome if body is not None else None).as_dict()


@router.get("/{demo_id}")
def get_demo(demo_id: int, demos: DemoService = Depends(get_demos)) -> dict:
    return demos.get(demo_id).as_dict()


@router.post("/{demo_id}/discard", dependencies=[Depends(require_operator)])
def discard_demo(demo_id: int, demos: DemoService = Depends(get_demos)) -> dict:
    return demos.discard(demo_id).as_dict()


@router.get("/{demo_id}/timeline")
def demo_timeline(demo_id: int, demos: DemoService = Depends(get_demos)) -> dict:
    """Frame times per image stream and the joint path at 30 Hz, for scrubbing and the 3D replay."""
    reader = EpisodeReader(demos.episode_path(demo_id))
    out = {"demo": demos.get(demo_id).as_dict(), "streams": {}}
    for s in ("realsense", "gelsight", "evetac"):
        if s in reader.streams():
            out["streams"][s] = [round(float(t), 4) for t in reader.timestamps(s)]
    t = reader.timestamps("proprio")
    if len(t):
        grid = np.arange(t[0], t[-1], 1.0 / REPLAY_RATE_HZ)
        idx = np.clip(np.searchsorted(t, grid), 0, len(t) - 1)
        q = reader.read("proprio", "q", idx)
        out["joint_path"] = {"t_s": grid.round(4).tolist(), "q_rad": q.round(5).tolist()}
    return out


@router.get("/{demo_id}/frames/{sensor}/{index}")
def demo_frame(demo_id: int, sensor: str, index: int, demos: DemoService = Depends(get_demos)) -> Response:
    """One recorded frame as JPEG (404 outside the recorded range)."""
    reader = EpisodeReader(demos.episode_path(demo_id))
    if sensor not in ("realsense", "gelsight", "evetac") or sensor not in reader.streams():
        raise KeyError(f"demo {demo_id} has no {sensor!r} stream")
    n = reader.frame_counts.get(sensor, 0)
    if not 0 <= index < n:
        raise KeyError(f"frame {index} outside 0..{n - 1}")
    frame = reader.read(sensor, "frames", np.array([index]))[0]
    return Response(encode_jpeg(frame), media_type="image/jpeg", headers={"Cache-Control": "max-age=3600"})


@router.post("/{demo_id}/replay", dependencies=[Depends(require_operator)])
def replay_in_viser(demo_id: int, services=Depends(get_services), speed: float = Query(1.0, gt=0.0, le=10.0)) -> dict:
    """Replay the demo's joint path in the 3D view."""
    data = demo_timeline(demo_id, services.demos)
    path = data.get("joint_path")
    if services.live_view is None or path is None:
        return {"replaying": False, "reason": "no 3D view" if services.live_view is None else "no proprio samples"}
    t = np.asarray(path["t_s"]) / speed
    services.live_view.play_joint_trajectory(t - t[0], np.asarray(path["q_rad"]))
    return {"replaying": True, "duration_s": float(t[-1] - t[0])}
