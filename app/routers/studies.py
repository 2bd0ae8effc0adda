"""Studies: the sensor-combination study of thesis chapter 6, started, followed and reported."""

from __future__ import annotations

from fastapi import APIRouter

from tactilab.app.errors import error_responses
from tactilab.app.limits import NamePath
from tactilab.app.responses import Study, StudyReport
from tactilab.app.schemas import StudyStart
from tactilab.app.security import operator_only
from tactilab.app.services import StudiesDep

router = APIRouter(prefix="/api/studies", tags=["studies"])


@router.get("", response_model=list[Study])
def list_studies(studies: StudiesDep) -> list[dict]:
    return studies.list()


@router.post("", status_code=202, response_model=Study, **operator_only(400, 409, 413))
def start_study(body: StudyStart, studies: StudiesDep) -> dict:
    """Start (or resume) a study in a background process; finished stages are not redone."""
    return studies.start(body.plan, body.name, body.workers)


@router.get("/{name}", response_model=Study, responses=error_responses(404))
def get_study(name: NamePath, studies: StudiesDep) -> dict:
    return studies.get(name)


@router.get("/{name}/report", response_model=StudyReport, responses=error_responses(404, 410))
def study_report(name: NamePath, studies: StudiesDep) -> dict:
    """Fig 6.1–6.5 and Table 6.1 from the study's trials, beside the thesis numbers, and stage times."""
    return studies.report(name)
