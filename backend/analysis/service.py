"""Analyses the dashboard asks for: results per sensor combination, λ of one trial, pose recovery (cached)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from sqlalchemy.orm import sessionmaker

from tactilab.backend.errors import Conflict, NotFound
from tactilab.backend.storage.models import AnalysisCacheRow
from tactilab.backend.training.policies import get_policy, require_export
from tactilab.backend.trials.records import TrialRecords
from tactilab.backend.views import figures_analysis
from tactilab.backend.views.results import results_by_combination, results_figures
from tactilab.policy.analysis import responsiveness_by_modality

DEFAULT_OBS_HORIZON = 2
"""Observation horizon assumed when a policy's manifest cannot be read any more."""


class AnalysisService:
    """Analyses over the trials in ``sessions`` and the arrays under ``data_dir``."""

    def __init__(self, sessions: sessionmaker, data_dir: Path):
        self.sessions = sessions
        self.records = TrialRecords(sessions, data_dir)

    def results(self, policy_ids: set[int] | None = None) -> dict:
        """Per sensor combination: success grid, mean, marginals and robustness, with their figures."""
        data = results_by_combination(self.sessions, policy_ids)
        return {**data, "figures": results_figures(data)}

    def responsiveness(self, trial_id: int) -> dict:
        """λ per modality over the trial with first contact / ignition / end markers."""
        trial = self.records.get(trial_id)
        arrays = self.records.arrays(trial_id)
        latents = {k[len("latent_") :]: v for k, v in arrays.items() if k.startswith("latent_")}
        policy = get_policy(self.sessions, trial["policy_id"])
        if "t_s" not in arrays or not latents:
            raise Conflict(f"trial {trial_id} stored no per-inference latents; λ needs them")
        try:
            t, lambdas = responsiveness_by_modality(latents, arrays["t_s"], obs_horizon=_obs_horizon(policy.export_dir))
        except ValueError as exc:  # e.g. a trial stopped after fewer inferences than the horizon
            raise Conflict(f"trial {trial_id}: λ cannot be computed ({exc})") from exc
        return {
            "trial": trial,
            "t_s": np.asarray(t).tolist(),
            "lambda": {k: np.asarray(v).tolist() for k, v in lambdas.items()},
            "figure": figures_analysis.responsiveness_figure(
                t, lambdas, trial["events"], title=f"Trial {trial_id}: temporal responsiveness λ"
            ),
        }

    def cached_pose_recovery(self, policy_id: int, seed: int, n_pca: int) -> dict:
        """The stored similarity matrix; NotFound until :meth:`compute_pose_recovery` ran."""
        get_policy(self.sessions, policy_id)
        with self.sessions() as session:
            row = session.get(AnalysisCacheRow, _cache_key(policy_id, seed, n_pca))
            if row is None:
                raise NotFound(f"pose recovery of policy {policy_id} not computed yet (POST to compute)")
            return row.value

    def pose_recovery_computed(self, policy_id: int, seed: int, n_pca: int) -> bool:
        """Whether pose recovery with these settings is cached (NotFound only for an unknown policy)."""
        get_policy(self.sessions, policy_id)
        with self.sessions() as session:
            return session.get(AnalysisCacheRow, _cache_key(policy_id, seed, n_pca)) is not None

    def compute_pose_recovery(self, policy_id: int, seed: int, n_pca: int) -> dict:
        """Hold the match at each thesis pose, encode the frames, compare poses by cosine similarity; cached."""
        from tactilab.backend.analysis.pose_latents import collect_pose_latents

        policy = require_export(get_policy(self.sessions, policy_id))
        result = collect_pose_latents(policy.export_dir, seed=seed, n_pca=n_pca)
        value = _jsonable(
            {
                "policy": policy.as_dict(),
                **result.to_dict(include_latents=False),
                "figure": figures_analysis.pose_similarity_heatmap(
                    result.similarity, result.labels, sensors=policy.sensors, title=f"Pose similarity: {policy.combo}"
                ),
            }
        )
        with self.sessions() as session, session.begin():
            session.merge(AnalysisCacheRow(key=_cache_key(policy_id, seed, n_pca), value=value))
        return value


def _cache_key(policy_id: int, seed: int, n_pca: int) -> str:
    return f"pose-recovery:{policy_id}:seed={seed}:npca={n_pca}"


def _obs_horizon(export_dir: str) -> int:
    from tactilab.policy.runtime.onnx_policy import load_manifest

    try:
        return int(load_manifest(export_dir)["horizons"]["obs"])
    except (ValueError, KeyError, OSError):  # the export folder was moved or deleted since the trial
        return DEFAULT_OBS_HORIZON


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
