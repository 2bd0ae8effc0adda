"""Whether a policy's pose recovery is computed, as a 200 answer (the page asks before it fetches)."""

from __future__ import annotations

from fastapi import APIRouter

from tactilab.app.errors import error_responses
from tactilab.app.limits import IdPath, PcaComponentsQuery, SeedQuery
from tactilab.app.responses import PoseRecoveryStatus
from tactilab.app.services import AnalysisDep

router = APIRouter(prefix="/api/analysis", tags=["analysis"])


@router.get("/pose-recovery/{policy_id}/status", response_model=PoseRecoveryStatus, responses=error_responses(404))
def pose_recovery_status(
    policy_id: IdPath,
    analysis: AnalysisDep,
    seed: SeedQuery = 0,
    n_pca: PcaComponentsQuery = 1,
) -> dict:
    """``computed``: whether these settings are cached; 404 only for an unknown policy."""
    return {"policy_id": policy_id, "computed": analysis.pose_recovery_computed(policy_id, seed, n_pca)}
