"""The stored side of trials for the API: lists, one trial, verdicts, tallies, perturbation log, arrays.

Running trials and campaigns is :class:`~tactilab.backend.trials.service.TrialService`; this
service only reads and logs, each call one transaction of :mod:`tactilab.backend.trials.store`.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import sessionmaker

from tactilab.backend.errors import Gone
from tactilab.backend.storage.models import PerturbationRow
from tactilab.backend.trials import store

MAX_PAGE = 5000
"""Most rows one list call returns."""


class TrialRecords:
    """Trials, campaigns, tallies and perturbations as stored in ``sessions`` / ``data_dir``."""

    def __init__(self, sessions: sessionmaker, data_dir: Path):
        self.sessions = sessions
        self.data_dir = Path(data_dir)

    def list(self, policy_id: int | None = None, campaign_id: int | None = None, limit: int = 200, offset: int = 0) -> list[dict]:
        return store.list_trials(self.sessions, policy_id, campaign_id, min(max(limit, 1), MAX_PAGE), max(offset, 0))

    def get(self, trial_id: int) -> dict:
        return store.get_trial(self.sessions, trial_id)

    def log_outcome(self, trial_id: int, outcome: str, note: str = "") -> dict:
        return store.log_outcome(self.sessions, trial_id, outcome, note)

    def outcome_log(self, trial_id: int) -> list[dict]:
        """Every verdict logged on the trial, oldest first; the last one is in effect."""
        return store.outcome_log(self.sessions, trial_id)

    def tallies(self, campaign_id: int | None = None) -> list[dict]:
        return store.tallies(self.sessions, campaign_id)

    def campaigns(self) -> list[dict]:
        return store.list_campaigns(self.sessions)

    def perturbations(self, trial_id: int) -> list[dict]:
        return self.get(trial_id)["perturbations"]

    def recent_perturbations(self, limit: int = 500) -> list[dict]:
        """The newest ``limit`` logged perturbations of all trials, newest first."""
        with self.sessions() as session:
            query = select(PerturbationRow).order_by(PerturbationRow.id.desc()).limit(min(max(limit, 1), MAX_PAGE))
            return [store.perturbation_dict(p) for p in session.scalars(query)]

    def arrays(self, trial_id: int) -> dict[str, np.ndarray]:
        """The stored arrays of a finished trial; NotFound without any, Gone if the file was deleted."""
        try:
            return store.load_artifact(self.data_dir, self.sessions, trial_id)
        except FileNotFoundError as exc:
            raise Gone(f"trial {trial_id}: its stored arrays were deleted") from exc
        except (OSError, ValueError, zipfile.BadZipFile) as exc:  # a truncated or overwritten .npz
            raise Gone(f"trial {trial_id}: its stored arrays can no longer be read ({type(exc).__name__})") from exc
