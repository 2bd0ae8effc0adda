"""The recorded datasets for the API: their names and per-pose count grids."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import sessionmaker

from tactilab.backend.demos.catalog import dataset_stats
from tactilab.backend.storage.models import DatasetRow


class DatasetService:
    """Datasets in ``sessions``: all with their Table 5.1 grids, or one by name (NotFound)."""

    def __init__(self, sessions: sessionmaker):
        self.sessions = sessions

    def list(self) -> list[dict]:
        with self.sessions() as session:
            names = list(session.scalars(select(DatasetRow.name).order_by(DatasetRow.name)))
        return [dataset_stats(self.sessions, name) for name in names]

    def get(self, name: str) -> dict:
        return dataset_stats(self.sessions, name)
