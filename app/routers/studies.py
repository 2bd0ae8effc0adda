"""Studies: the sensor-combination study of thesis chapter 6, started, followed and reported."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from pydantic import BaseModel, ConfigDict, Field

from tactilab.backend.study.plan import STUDY_PLANS
from tactilab.backend.study.report import build_report
from tactilab.app.security import require_operator
from tactilab.app.services import Services, get_services

router = APIRouter(prefix="/api/studies", tags=["studies"])


class StudyStart(BaseModel):
    model_config = ConfigDict(extra="forbid")
    plan: str = Field(default="thesis", pattern="^(thesis|tiny)$")
    name: str | None = Field(default=None, min_length=1, max_length=64, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    workers: int | None = Field(default=None, ge=1, le=32)


@router.get("")
def list_studies(services: Services = Depends(get_services)) -> list[dict]:
    return services.studies.list()


@router.post("", status_code=202, dependencies=[Depends(require_operator)])
def start_study(body: StudyStart, services: Services = Depends(get_services)) -> dict:
    """Start (or resume) a study in a background process; finished stages are not redone."""
    return services.studies.start(body.plan, body.name, body.workers)


@router.get("/{name}")
def get_study(name: str, services: Services = Depends(get_services)) -> dict:
    return services.studies.get(name)


@router.get("/{name}/report")
def study_report(name: str, services: Services = Depends(get_services)) -> dict:
    """Fig 6.1–6.5 and Table 6.1 from the study's trials, beside the thesis numbers, and stage times."""
    info = services.studies.get(name)
    plan = STUDY_PLANS.get(info["plan"] or "thesis", STUDY_PLANS["thesis"])
    return build_report(services.settings.data_dir, services.sessions, plan, name)
