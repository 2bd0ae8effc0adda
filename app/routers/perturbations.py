"""Perturbations: apply (live simulated trial) and log (any trial, from any program)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from tactilab.app.errors import error_responses
from tactilab.app.limits import IdPath
from tactilab.app.responses import Perturbation
from tactilab.app.schemas import PerturbationIn
from tactilab.app.security import operator_only
from tactilab.app.services import RecordsDep, TrialsDep
from tactilab.backend.trials.records import MAX_PAGE

router = APIRouter(prefix="/api", tags=["perturbations"])


@router.post(
    "/trials/{trial_id}/perturbations", status_code=201, response_model=Perturbation, **operator_only(400, 404, 409, 413)
)
def add_perturbation(trial_id: IdPath, body: PerturbationIn, trials: TrialsDep) -> dict:
    """Log a perturbation of a trial; during a live simulated trial it is also applied (``applied``)."""
    return trials.apply_perturbation(trial_id, body.type, body.start, body.duration, body.magnitude)


@router.get("/trials/{trial_id}/perturbations", response_model=list[Perturbation], responses=error_responses(404))
def trial_perturbations(trial_id: IdPath, records: RecordsDep) -> list[dict]:
    return records.perturbations(trial_id)


@router.get("/perturbations", response_model=list[Perturbation])
def all_perturbations(records: RecordsDep, limit: Annotated[int, Query(ge=1, le=MAX_PAGE)] = 500) -> list[dict]:
    """The newest logged perturbations of all trials, newest first."""
    return records.recent_perturbations(limit)
