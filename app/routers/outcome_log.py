"""A trial's outcome log: every verdict the operator posted, oldest first."""

from __future__ import annotations

from fastapi import APIRouter

from tactilab.app.errors import error_responses
from tactilab.app.limits import IdPath
from tactilab.app.responses import OutcomeEntry
from tactilab.app.services import RecordsDep

router = APIRouter(prefix="/api", tags=["trials"])


@router.get("/trials/{trial_id}/outcomes", response_model=list[OutcomeEntry], responses=error_responses(404))
def outcome_log(trial_id: IdPath, records: RecordsDep) -> list[dict]:
    """Every operator verdict on the trial (time, outcome, note, source); the last one is in effect."""
    return records.outcome_log(trial_id)
