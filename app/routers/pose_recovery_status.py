"""Whether a policy's pose recovery is computed, as a 200 answer (the page asks before it fetches)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from tactilab.app.errors import error_responses
from tactilab.app.limits import MAX_SEED, IdPath
from tactilab.app.responses import PoseRecoveryStatus
from tactilab.app.services import AnalysisDep

router = APIRouter(prefix="/api/analysis", tags=["analysis"])


@router.get("/pose-recovery/{policy_id}/status", response_model=PoseRecoveryStatus, responses=error_responses(404))
def pose_recovery_status(
    policy_id: IdPath,
    analysis: AnalysisDep,
    seed: Annotated[int, Query(ge=0, le=MAX_SEED)] = 0,
    n_pca: Annotated[int, Query(ge=1, le=16)] = 1,
) -> dict:
    """``computed``: whether these settings are cached; 404 only for an unknown policy."""
    return {"policy_id": policy_id, "computed": analysis.pose_recovery_computed(policy_id, seed, n_pca)}
