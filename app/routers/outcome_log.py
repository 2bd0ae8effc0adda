"""A trial's outcome log: every verdict the operator posted, oldest first."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Path

from tactilab.backend.trials import store
from tactilab.app.services import get_sessions

router = APIRouter(prefix="/api", tags=["trials"])


@router.get("/trials/{trial_id}/outcomes")
def outcome_log(trial_id: int = Path(ge=1, le=2**63 - 1), sessions=Depends(get_sessions)) -> list[dict]:
    """Every operator verdict on the trial (time, outcome, note, source); the last one is in effect."""
    return store.outcome_log(sessions, trial_id)
