"""Policies: the exported models trials can run."""

from __future__ import annotations

from fastapi import APIRouter

from tactilab.app.errors import error_responses
from tactilab.app.limits import IdPath
from tactilab.app.responses import Policy
from tactilab.app.schemas import PolicyRegister
from tactilab.app.security import operator_only
from tactilab.app.services import PoliciesDep

router = APIRouter(prefix="/api/policies", tags=["policies"])


@router.get("", response_model=list[Policy])
def all_policies(policies: PoliciesDep) -> list[dict]:
    return [p.as_dict() for p in policies.list()]


@router.post("", status_code=201, response_model=Policy, **operator_only(400, 409, 413))
def add_policy(body: PolicyRegister, policies: PoliciesDep) -> dict:
    """Register an export folder (``tactilab export`` output) as a policy (409: another policy owns the folder)."""
    return policies.register(body.export_dir, name=body.name).as_dict()


@router.get("/{policy_id}", response_model=Policy, responses=error_responses(404))
def one_policy(policy_id: IdPath, policies: PoliciesDep) -> dict:
    return policies.get(policy_id).as_dict()
