"""Training jobs: start, list with live progress, metrics, cancel, resume, export."""

from __future__ import annotations

from fastapi import APIRouter

from tactilab.app.errors import error_responses
from tactilab.app.limits import IdPath
from tactilab.app.responses import Job
from tactilab.app.schemas import ExportStart, TrainStart
from tactilab.app.security import operator_only
from tactilab.app.services import JobsDep

router = APIRouter(prefix="/api/jobs", tags=["jobs"])


@router.get("", response_model=list[Job])
def list_jobs(jobs: JobsDep) -> list[dict]:
    return jobs.list()


@router.post("", status_code=202, response_model=Job, **operator_only(400, 404, 409, 413))
def start_job(body: TrainStart, jobs: JobsDep) -> dict:
    """Train a policy for one sensor combination as a background process (404: no such dataset)."""
    return jobs.start_training(
        body.dataset, list(body.sensors), body.preset, body.epochs, body.max_steps, body.seed, body.preset_overrides
    )


@router.get("/{job_id}", response_model=Job, responses=error_responses(404))
def get_job(job_id: IdPath, jobs: JobsDep) -> dict:
    return jobs.get(job_id)


@router.get("/{job_id}/metrics", response_model=list[dict], responses=error_responses(404))
def job_metrics(job_id: IdPath, jobs: JobsDep) -> list[dict]:
    """One row per finished epoch (train loss, test loss, test action error in mm / degrees)."""
    return jobs.metrics(job_id)


@router.post("/{job_id}/cancel", response_model=Job, **operator_only(404, 413))
def cancel_job(job_id: IdPath, jobs: JobsDep) -> dict:
    return jobs.cancel(job_id)


@router.post("/{job_id}/resume", response_model=Job, **operator_only(404, 409, 410, 413))
def resume_job(job_id: IdPath, jobs: JobsDep) -> dict:
    """Continue a cancelled or killed job from its last checkpoint (410: its run folder was deleted)."""
    return jobs.resume(job_id)


@router.post("/{job_id}/export", status_code=202, response_model=Job, **operator_only(400, 404, 409, 410, 413))
def export_job(job_id: IdPath, jobs: JobsDep, body: ExportStart | None = None) -> dict:
    """Export the best checkpoint to ONNX (parity-checked) into the policy's own folder and register it."""
    return jobs.export(job_id, name=body.name if body else None)
