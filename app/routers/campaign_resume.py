"""Resume a campaign that did not finish: only its missing trials run."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Path

from tactilab.backend.trials.service import TrialService
from tactilab.app.security import require_operator
from tactilab.app.services import get_trials

router = APIRouter(prefix="/api", tags=["trials"])


@router.post("/campaigns/{campaign_id}/resume", status_code=202, dependencies=[Depends(require_operator)])
def resume_campaign(campaign_id: int = Path(ge=1, le=2**63 - 1), trials: TrialService = Depends(get_trials)) -> dict:
    """Run the trials an interrupted, cancelled or stopped campaign is missing (409 while anything runs)."""
    return trials.resume_campaign(campaign_id) | {"status": "running"}
