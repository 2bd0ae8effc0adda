"""Whether a policy's pose recovery is computed, as a 200 answer (the page asks before it fetches)."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from tactilab.app.routers.analysis import cached_pose_recovery
from tactilab.app.services import get_sessions
from tactilab.backend.training.policies import get_policy

router = APIRouter(prefix="/api/analysis", tags=["analysis"])


@router.get("/pose-recovery/{policy_id}/status")
def pose_recovery_status(policy_id: int, seed: int = 0, n_pca: int = 1, sessions=Depends(get_sessions)) -> dict:
    """``{"computed": bool}`` for these settings; 404 only for an unknown policy."""
    get_policy(sessions, policy_id)
    try:
        cached_pose_recovery(policy_id, seed, n_pca, sessions)
    except KeyError:
        return {"policy_id": policy_id, "computed": False}
    return {"policy_id": policy_id, "computed": True}
