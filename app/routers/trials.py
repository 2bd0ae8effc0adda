"""Trials and campaigns: run, list, log outcomes, tallies."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from tactilab.app.errors import error_responses
from tactilab.app.limits import IdPath, IdQuery
from tactilab.app.responses import Accepted, Campaign, Cancelling, LoggedOutcome, Stopping, Tally, Trial
from tactilab.app.schemas import CampaignStart, OutcomeIn, TrialStart
from tactilab.app.security import operator_only
from tactilab.app.services import RecordsDep, TrialsDep
from tactilab.backend.analysis.intervals import rate_with_interval
from tactilab.backend.trials.records import MAX_PAGE
from tactilab.backend.trials.service import CampaignRequest, TrialRequest
from tactilab.robot.sim.cell import THESIS_POSES, MatchPose
from tactilab.robot.sim.perturbation import Perturbation, PerturbationKind

router = APIRouter(prefix="/api", tags=["trials"])


@router.post("/trials", status_code=202, response_model=Accepted, **operator_only(400, 404, 409, 410, 413, 503))
def start_trial(body: TrialStart, trials: TrialsDep) -> Accepted:
    """Run one trial live (real time) on the simulator; optional perturbations at trial times."""
    schedule = tuple(
        Perturbation(PerturbationKind(p.type), duration_s=p.duration, magnitude=p.magnitude, at_s=p.start or 0.0)
        for p in body.perturbations
    )
    trial_id = trials.start_trial(TrialRequest(body.policy_id, body.coverage_mm, body.angle_deg, body.seed, schedule))
    return Accepted(id=trial_id, status="running")


@router.post("/trials/stop", response_model=Stopping, **operator_only(413))
def stop_trial(trials: TrialsDep) -> dict:
    trials.stop_trial()
    return {"stopping": True}


@router.get("/trials", response_model=list[Trial])
def list_trials(
    records: RecordsDep,
    policy_id: IdQuery = None,
    campaign_id: IdQuery = None,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE)] = 200,
    offset: Annotated[int, Query(ge=0, le=2**62)] = 0,
) -> list[dict]:
    return records.list(policy_id, campaign_id, limit, offset)


@router.get("/trials/{trial_id}", response_model=Trial, responses=error_responses(404))
def get_trial(trial_id: IdPath, records: RecordsDep) -> dict:
    return records.get(trial_id)


@router.post("/trials/{trial_id}/outcome", response_model=LoggedOutcome, **operator_only(400, 404, 413))
def post_outcome(trial_id: IdPath, body: OutcomeIn, records: RecordsDep) -> dict:
    """The operator's verdict (success or a failure mode); it overrides the automatic one."""
    return records.log_outcome(trial_id, body.outcome, body.note)


@router.get("/tallies", response_model=list[Tally])
def tallies(records: RecordsDep, campaign_id: IdQuery = None) -> list[dict]:
    """Success per policy × pose (× perturbation type) over decided trials."""
    return [{**row, "ci95": rate_with_interval(row["successes"], row["n"])["ci95"]} for row in records.tallies(campaign_id)]


@router.post("/campaigns", status_code=202, response_model=Accepted, **operator_only(400, 404, 409, 410, 413))
def start_campaign(body: CampaignStart, trials: TrialsDep) -> Accepted:
    """Policy × poses × N trials in worker processes, as fast as the CPU allows."""
    poses = tuple(MatchPose(p.coverage_mm, p.angle_deg) for p in body.poses) if body.poses else THESIS_POSES
    cid = trials.start_campaign(
        CampaignRequest(body.policy_id, poses, body.trials_per_pose, body.perturbation, body.seed, body.workers, body.name)
    )
    return Accepted(id=cid, status="running")


@router.post("/campaigns/cancel", response_model=Cancelling, **operator_only(413))
def cancel_campaign(trials: TrialsDep) -> dict:
    trials.cancel_campaign()
    return {"cancelling": True}


@router.get("/campaigns", response_model=list[Campaign])
def list_campaigns(records: RecordsDep) -> list[dict]:
    return records.campaigns()
