"""Analysis: results figures, temporal responsiveness of a trial, pose-recovery similarity."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Depends

from tactilab.backend.views import figures_analysis
from tactilab.backend.training.policies import get_policy
from tactilab.backend.views.results import results_by_combination, results_figures
from tactilab.backend.storage.models import AnalysisCacheRow
from tactilab.backend.trials import store
from tactilab.policy.analysis import responsiveness_by_modality
from tactilab.app.schemas import PoseRecoveryIn
from tactilab.app.security import require_operator
from tactilab.app.services import Services, get_services, get_sessions

router = APIRouter(prefix="/api/analysis", tags=["analysis"])


@router.get("/results")
def results(policy_ids: str | None = None, sessions=Depends(get_sessions)) -> dict:
    """Per sensor combination: success grid (Fig 6.2), mean (Fig 6.1), marginals (Fig 6.3), robustness (Table 6.1)."""
    ids = {int(v) for v in policy_ids.split(",") if v.strip()} if policy_ids else None
    data = results_by_combination(sessions, ids)
    return {**data, "figures": results_figures(data)}


@router.get("/responsiveness/{trial_id}")
def responsiveness(trial_id: int, services: Services = Depends(get_services)) -> dict:
    """λ per modality over the trial (eq. 5.2) with first contact / ignition / end (Fig 6.4)."""
    trial = store.get_trial(services.sessions, trial_id)
    arrays = store.load_artifact(services.settings.data_dir,
                                 services.sessions, trial_id)
    latents = {k[len("latent_"):]: v for k, v in arrays.items() if k.startswith("latent_")}
    policy = get_policy(services.sessions, trial["policy_id"])
    obs_horizon = 2
    try:
        from tactilab.policy.runtime.onnx_policy import load_manifest

        obs_horizon = int(load_manifest(policy.export_dir)["horizons"]["obs"])
    except (ValueError, KeyError, OSError):
        pass
    t, lambdas = responsiveness_by_modality(latents, arrays["t_s"], obs_horizon=obs_horizon)
    events = trial["events"]
    return {
        "trial": trial,
        "t_s": np.asarray(t).tolist(),
        "lambda": {k: np.asarray(v).tolist() for k, v in lambdas.items()},
        "figure": figures_analysis.responsiveness_figure(t, lambdas, events, title=f"Trial {trial_id}: temporal responsiveness λ"),
    }


def _cache_key(policy_id: int, body: PoseRecoveryIn) -> str:
    return f"pose-recovery:{policy_id}:seed={body.seed}:npca={body.n_pca}"


@router.get("/pose-recovery/{policy_id}")
def cached_pose_recovery(policy_id: int, seed: int = 0, n_pca: int = 1, sessions=Depends(get_sessions)) -> dict:
    """The cached similarity matrix (404 until computed with POST)."""
    get_policy(sessions, policy_id)
    with sessions() as session:
        row = session.get(AnalysisCacheRow, _cache_key(policy_id, PoseRecoveryIn(seed=seed, n_pca=n_pca)))
        if row is None:
            raise KeyError(f"pose recovery of policy {policy_id} not computed yet (POST to compute)")
        return row.value


@router.post("/pose-recovery/{policy_id}", dependencies=[Depends(require_operator)])
def compute_pose_recovery(policy_id: int, body: PoseRecoveryIn | None = None, services: Services = Depends(get_services)) -> dict:
    """Hold the robot at home with the match at each of the 18 poses, encode the latest frames,
    compare poses by cosine similarity (eq. 5.3–5.5, Fig 6.5); cached."""
    from tactilab.backend.analysis import collect_pose_latents

    body = body or PoseRecoveryIn()
    policy = get_policy(services.sessions, policy_id)
    result = collect_pose_latents(policy.export_dir, seed=body.seed, n_pca=body.n_pca)
    value = {
        "policy": policy.as_dict(),
        **result.to_dict(include_latents=False),
        "figure": figures_analysis.pose_similarity_heatmap(result.similarity, result.labels, sensors=policy.sensors,
                                                           title=f"Pose similarity: {policy.combo}"),
    }
    value = _jsonable(value)
    with services.sessions() as session, session.begin():
        session.merge(AnalysisCacheRow(key=_cache_key(policy_id, body), value=value))
    return value


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v
