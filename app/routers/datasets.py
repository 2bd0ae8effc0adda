"""Datasets: list and the per-pose count grid (Table 5.1)."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from sqlalchemy import select

from tactilab.backend.demos.catalog import dataset_stats
from tactilab.backend.storage.models import DatasetRow
from tactilab.app.services import get_sessions

router = APIRouter(prefix="/api/datasets", tags=["datasets"])


@router.get("")
def list_datasets(sessions=Depends(get_sessions)) -> list[dict]:
    with sessions() as session:
        names = [r.name for r in session.scalars(select(DatasetRow).order_by(DatasetRow.name))]
    return [dataset_stats(sessions, n) for n in names]


@router.get("/{name}")
def get_dataset(name: str, sessions=Depends(get_sessions)) -> dict:
    """Counts per pose (3 × 6 grid), outcomes, frames; 404 for an unknown dataset."""
    return dataset_stats(sessions, name)
