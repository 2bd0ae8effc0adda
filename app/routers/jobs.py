"""Training jobs: start, list with live progress, metrics, cancel, resume, export."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from tactilab.backend.training.jobs import JobService
from tactilab.app.schemas import ExportStart, TrainStart
from tactilab.app.security import require_operator
from tactilab.app.services import get_jobs

router = APIRouter(prefix="/api/jobs", tags=["jobs"])


@router.get("")
def list_jobs(jobs: JobService = Depends(get_jobs)) -> list[dict]:
    return jobs.list()


@router.post("", status_code=202, dependencies=[Depends(require_operator)])
def start_job(body: TrainStart, jobs: JobService = Depends(get_jobs)) -> dict:
    """Train a policy for one sensor combination as a background process."""
    return jobs.start_training(body.dataset, list(body.sensors), body.preset, body.epochs, body.max_steps, body.seed,
                               body.preset_overrides)


@router.get("/{job_id}")
def get_job(job_id: int, jobs: JobService = Depends(get_jobs)) -> dict:
    return jobs.get(job_id)


@router.get("/{job_id}/metrics")
def job_metrics(job_id: int, jobs: JobService = Depends(get_jobs)) -> list[dict]:
    """One row per finished epoch (train loss, test loss, test action error in mm / degrees)."""
    return jobs.metrics(job_id)


@router.post("/{job_id}/cancel", dependencies=[Depends(require_operator)])
def cancel_job(job_id: int, jobs: JobService = Depends(get_jobs)) -> dict:
    return jobs.cancel(job_id)


@router.post("/{job_id}/resume", dependencies=[Depends(require_operator)])
def resume_job(job_id: int, jobs: JobService = Depends(get_jobs)) -> dict:
    return jobs.resume(job_id)


@router.post("/{job_id}/export", status_code=202, dependencies=[Depends(require_operator)])
def export_job(job_id: int, body: ExportStart | None = None, jobs: JobService = Depends(get_jobs)) -> dict:
    """Export the best checkpoint to ONNX (parity-checked) and register it as a policy."""
    return jobs.export(job_id, name=body.name if body else None)
