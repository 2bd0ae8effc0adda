"""The demos a training run learns from, read from the dataset catalog (SQLite)."""

from __future__ import annotations

from pathlib import Path

from tactilab.backend.demos.catalog import list_demos
from tactilab.backend.errors import NotFound
from tactilab.backend.storage.db import default_database_url, init_db
from tactilab.policy.data.recorded import RecordedDemo


def training_demos(data_dir: Path | str, dataset: str, database_url: str | None = None) -> list[RecordedDemo]:
    """The ``complete`` demos of ``dataset`` under ``data_dir``; KeyError naming it if there is none or no data folder."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise NotFound(f"dataset {dataset!r} not found: data folder {str(data_dir)!r} does not exist")
    sessions = init_db(database_url or default_database_url(data_dir))
    demos = [
        RecordedDemo(d.id, d.coverage_class_mm, d.angle_class_deg, data_dir / d.episode_path)
        for d in list_demos(sessions, dataset)
        if d.status == "complete"
    ]
    if not demos:
        raise NotFound(f"dataset {dataset!r} not found (no complete demos in {str(data_dir)!r})")
    return demos


def demos_for(config) -> list[RecordedDemo]:
    """:func:`training_demos` of a :class:`~tactilab.policy.train.config.TrainConfig`."""
    return training_demos(config.data_dir, config.dataset, config.database_url)
