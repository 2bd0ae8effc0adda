"""Resume a campaign that did not finish: only its missing trials run."""

from __future__ import annotations

from fastapi import APIRouter

from tactilab.app.limits import IdPath
from tactilab.app.responses import CampaignResumed
from tactilab.app.security import operator_only
from tactilab.app.services import TrialsDep

router = APIRouter(prefix="/api", tags=["trials"])


@router.post(
    "/campaigns/{campaign_id}/resume", status_code=202, response_model=CampaignResumed, **operator_only(404, 409, 410, 413)
)
def resume_campaign(campaign_id: IdPath, trials: TrialsDep) -> dict:
    """Run the trials an interrupted, cancelled or stopped campaign is missing (409 while anything runs)."""
    return trials.resume_campaign(campaign_id) | {"status": "running"}
