"""Demos: record (start / stop / discard), list, and replay an episode's frames."""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Path, Query, Response

from tactilab.app.errors import error_responses
from tactilab.app.limits import INT64_MAX, IdPath
from tactilab.app.responses import Accepted, ActiveRecording, Demo, Replay, Timeline
from tactilab.app.schemas import DemoStart, DemoStop
from tactilab.app.security import operator_only
from tactilab.app.services import DemosDep, LiveViewDep, ReplayDep
from tactilab.backend.demos.recorder import DemoRequest

router = APIRouter(prefix="/api/demos", tags=["demos"])
GONE = error_responses(404, 409, 410)
"""Reading an episode: unknown demo, still recording, discarded or deleted."""


@router.get("", response_model=list[Demo])
def list_demos(demos: DemosDep, dataset: Annotated[str | None, Query(max_length=64)] = None) -> list[dict]:
    return [d.as_dict() for d in demos.list(dataset)]


@router.get("/active", response_model=ActiveRecording)
def active_recording(demos: DemosDep) -> dict:
    return {"active": demos.active}


@router.post("", status_code=202, response_model=Accepted, **operator_only(400, 409, 413, 503))
def start_recording(body: DemoStart, demos: DemosDep) -> Accepted:
    """Record one demonstration at the labelled pose: the simulator's expert performs it, or, on
    hardware, the robot goes into teaching mode and the operator guides it until stop."""
    demo_id = demos.start(DemoRequest(body.dataset, body.coverage_mm, body.angle_deg, body.seed, body.note))
    return Accepted(id=demo_id, status="recording")


@router.post("/stop", response_model=Demo, **operator_only(400, 409, 413))
def stop_recording(demos: DemosDep, body: DemoStop | None = None) -> dict:
    """End the recording (kept); on hardware ``outcome`` is the operator's label of the demonstration."""
    return demos.stop(body.outcome if body is not None else None).as_dict()


@router.get("/{demo_id}", response_model=Demo, responses=error_responses(404))
def get_demo(demo_id: IdPath, demos: DemosDep) -> dict:
    return demos.get(demo_id).as_dict()


@router.post("/{demo_id}/discard", response_model=Demo, **operator_only(404, 409, 413))
def discard_demo(demo_id: IdPath, demos: DemosDep) -> dict:
    return demos.discard(demo_id).as_dict()


@router.get("/{demo_id}/timeline", response_model=Timeline, responses=GONE)
def demo_timeline(demo_id: IdPath, replay: ReplayDep) -> dict:
    """Frame times per image stream and the joint path at 30 Hz, for scrubbing and the 3D replay."""
    return replay.timeline(demo_id)


@router.get(
    "/{demo_id}/frames/{sensor}/{index}",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}, "description": "the frame as JPEG"}, **GONE},
)
def demo_frame(
    demo_id: IdPath,
    sensor: Literal["realsense", "gelsight", "evetac"],
    index: Annotated[int, Path(ge=0, le=INT64_MAX)],
    replay: ReplayDep,
) -> Response:
    """One recorded frame as JPEG (404 outside the recorded range)."""
    jpeg = replay.frame_jpeg(demo_id, sensor, index)
    return Response(jpeg, media_type="image/jpeg", headers={"Cache-Control": "max-age=3600"})


@router.post("/{demo_id}/replay", response_model=Replay, **operator_only(404, 409, 410, 413))
def replay_in_viser(
    demo_id: IdPath, replay: ReplayDep, live_view: LiveViewDep, speed: Annotated[float, Query(gt=0.0, le=10.0)] = 1.0
) -> dict:
    """Replay the demo's joint path in the 3D view."""
    path = replay.timeline(demo_id).get("joint_path")
    if live_view is None or path is None:
        return {"replaying": False, "reason": "no 3D view" if live_view is None else "no proprio samples"}
    t = np.asarray(path["t_s"]) / speed
    live_view.play_joint_trajectory(t - t[0], np.asarray(path["q_rad"]))
    return {"replaying": True, "duration_s": float(t[-1] - t[0])}
