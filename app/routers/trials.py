"""Trials and campaigns: run, list, log outcomes, tallies."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from tactilab.backend.analysis.intervals import rate_with_interval
from tactilab.backend.trials import store
from tactilab.backend.trials.service import CampaignRequest, TrialRequest, TrialService
from tactilab.robot.sim.cell import THESIS_POSES, MatchPose
from tactilab.robot.sim.perturbation import Perturbation, PerturbationKind
from tactilab.app.schemas import Accepted, CampaignStart, OutcomeIn, TrialStart
from tactilab.app.security import require_operator
from tactilab.app.services import get_sessions, get_trials

router = APIRouter(prefix="/api", tags=["trials"])


@router.post("/trials", status_code=202, response_model=Accepted, dependencies=[Depends(require_operator)])
def start_trial(body: TrialStart, trials: TrialService = Depends(get_trials)) -> Accepted:
    """Run one trial live (real time) on the simulator; optional perturbations at trial times."""
    schedule = tuple(Perturbation(PerturbationKind(p.type), duration_s=p.duration, magnitude=p.magnitude, at_s=p.start or 0.0)
                     for p in body.perturbations)
    trial_id = trials.start_trial(TrialRequest(body.policy_id, body.coverage_mm, body.angle_deg, body.seed, schedule))
    return Accepted(id=trial_id, status="running")


@router.post("/trials/stop", dependencies=[Depends(require_operator)])
def stop_trial(trials: TrialService = Depends(get_trials)) -> dict:
    trials.stop_trial()
    return {"stopping": True}


@router.get("/trials")
def list_trials(policy_id: int | None = None, campaign_id: int | None = None, limit: int = 200, offset: int = 0,
                sessions=Depends(get_sessions)) -> list[dict]:
    return store.list_trials(sessions, policy_id, campaign_id, min(max(limit, 1), 5000), max(offset, 0))


@router.get("/trials/{trial_id}")
def get_trial(trial_id: int, sessions=Depends(get_sessions)) -> dict:
    return store.get_trial(sessions, trial_id)


@router.post("/trials/{trial_id}/outcome", dependencies=[Depends(require_operator)])
def post_outcome(trial_id: int, body: OutcomeIn, sessions=Depends(get_sessions)) -> dict:
    """The operator's verdict (success or a failure mode); it overrides the automatic one."""
    return store.log_outcome(sessions, trial_id, body.outcome, body.note)


@router.get("/tallies")
def tallies(campaign_id: int | None = None, sessions=Depends(get_sessions)) -> list[dict]:
    """Success per policy × pose (× perturbation type) over decided trials."""
    return [{**row, "ci95": rate_with_interval(row["successes"], row["n"])["ci95"]} for row in store.tallies(sessions, campaign_id)]


@router.post("/campaigns", status_code=202, response_model=Accepted, dependencies=[Depends(require_operator)])
def start_campaign(body: CampaignStart, trials: TrialService = Depends(get_trials)) -> Accepted:
    """Policy × poses × N trials in worker processes, as fast as the CPU allows."""
    poses = tuple(MatchPose(p.coverage_mm, p.angle_deg) for p in body.poses) if body.poses else THESIS_POSES
    cid = trials.start_campaign(CampaignRequest(body.policy_id, poses, body.trials_per_pose, body.perturbation, body.seed,
                                                body.workers, body.name))
    return Accepted(id=cid, status="running")


@router.post("/campaigns/cancel", dependencies=[Depends(require_operator)])
def cancel_campaign(trials: TrialService = Depends(get_trials)) -> dict:
    trials.cancel_campaign()
    return {"cancelling": True}


@router.get("/campaigns")
def list_campaigns(sessions=Depends(get_sessions)) -> list[dict]:
    return store.list_campaigns(sessions)
