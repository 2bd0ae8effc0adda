"""Perturbations: apply (live simulated trial) and log (any trial, from any program)."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from sqlalchemy import select

from tactilab.backend.storage.models import PerturbationRow
from tactilab.backend.trials import store
from tactilab.backend.trials.service import TrialService
from tactilab.app.schemas import PerturbationIn
from tactilab.app.security import require_operator
from tactilab.app.services import get_sessions, get_trials

router = APIRouter(prefix="/api", tags=["perturbations"])


@router.post("/trials/{trial_id}/perturbations", status_code=201, dependencies=[Depends(require_operator)])
def add_perturbation(trial_id: int, body: PerturbationIn, trials: TrialService = Depends(get_trials)) -> dict:
    """Log a perturbation of a trial; during a live simulated trial it is also applied (``applied``)."""
    return trials.apply_perturbation(trial_id, body.type, body.start, body.duration, body.magnitude)


@router.get("/trials/{trial_id}/perturbations")
def trial_perturbations(trial_id: int, sessions=Depends(get_sessions)) -> list[dict]:
    return store.get_trial(sessions, trial_id)["perturbations"]


@router.get("/perturbations")
def all_perturbations(limit: int = 500, sessions=Depends(get_sessions)) -> list[dict]:
    with sessions() as session:
        rows = session.scalars(select(PerturbationRow).order_by(PerturbationRow.id.desc()).limit(min(max(limit, 1), 5000)))
        return [store.perturbation_dict(p) for p in rows]
