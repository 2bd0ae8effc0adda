"""Analysis: results figures, temporal responsiveness of a trial, pose-recovery similarity."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from tactilab.app.errors import error_responses
from tactilab.app.limits import INT64_MAX, IdPath, PcaComponentsQuery, SeedQuery
from tactilab.app.responses import PoseRecovery, Responsiveness, Results
from tactilab.app.schemas import PoseRecoveryIn
from tactilab.app.security import operator_only
from tactilab.app.services import AnalysisDep
from tactilab.backend.errors import Invalid

router = APIRouter(prefix="/api/analysis", tags=["analysis"])
MAX_POLICY_IDS = 100


def parse_policy_ids(text: str | None) -> set[int] | None:
    """``"1,3"`` → ``{1, 3}``; Invalid naming ``policy_ids`` for anything but up to 100 ids."""
    if not text:
        return None
    parts = [v.strip() for v in text.split(",") if v.strip()]
    if len(parts) > MAX_POLICY_IDS or not all(v.isascii() and v.isdigit() and 1 <= int(v) <= INT64_MAX for v in parts):
        raise Invalid(
            f"policy_ids: up to {MAX_POLICY_IDS} comma-separated ids from 1 to {INT64_MAX}", field="policy_ids", location="query"
        )
    return {int(v) for v in parts}


@router.get("/results", response_model=Results)
def results(
    analysis: AnalysisDep,
    policy_ids: Annotated[str | None, Query(max_length=2000, description="comma-separated policy ids")] = None,
) -> dict:
    """Per sensor combination: success grid (Fig 6.2), mean (Fig 6.1), marginals (Fig 6.3), robustness (Table 6.1)."""
    return analysis.results(parse_policy_ids(policy_ids))


@router.get("/responsiveness/{trial_id}", response_model=Responsiveness, responses=error_responses(404, 409, 410))
def responsiveness(trial_id: IdPath, analysis: AnalysisDep) -> dict:
    """λ per modality over the trial (eq. 5.2) with first contact / ignition / end (Fig 6.4)."""
    return analysis.responsiveness(trial_id)


@router.get("/pose-recovery/{policy_id}", response_model=PoseRecovery, responses=error_responses(404))
def cached_pose_recovery(
    policy_id: IdPath,
    analysis: AnalysisDep,
    seed: SeedQuery = 0,
    n_pca: PcaComponentsQuery = 1,
) -> dict:
    """The cached similarity matrix (404 until computed with POST)."""
    return analysis.cached_pose_recovery(policy_id, seed, n_pca)


@router.post("/pose-recovery/{policy_id}", response_model=PoseRecovery, **operator_only(400, 404, 410, 413))
def compute_pose_recovery(policy_id: IdPath, analysis: AnalysisDep, body: PoseRecoveryIn | None = None) -> dict:
    """Hold the robot at home with the match at each of the 18 poses, encode the latest frames,
    compare poses by cosine similarity (eq. 5.3–5.5, Fig 6.5); cached."""
    body = body or PoseRecoveryIn()
    return analysis.compute_pose_recovery(policy_id, body.seed, body.n_pca)
