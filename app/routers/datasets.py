"""Datasets: list and the per-pose count grid (Table 5.1)."""

from __future__ import annotations

from fastapi import APIRouter

from tactilab.app.errors import error_responses
from tactilab.app.limits import NamePath
from tactilab.app.responses import DatasetStats
from tactilab.app.services import DatasetsDep

router = APIRouter(prefix="/api/datasets", tags=["datasets"])


@router.get("", response_model=list[DatasetStats])
def list_datasets(datasets: DatasetsDep) -> list[dict]:
    """Every dataset with its count grid."""
    return datasets.list()


@router.get("/{name}", response_model=DatasetStats, responses=error_responses(404))
def get_dataset(name: NamePath, datasets: DatasetsDep) -> dict:
    """Counts per pose (3 × 6 grid), outcomes, frames; 404 for an unknown dataset."""
    return datasets.get(name)
