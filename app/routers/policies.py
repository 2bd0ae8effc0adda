"""Policies: the exported models trials can run."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from tactilab.backend.training.policies import get_policy, list_policies, register_policy
from tactilab.app.schemas import PolicyRegister
from tactilab.app.security import require_operator
from tactilab.app.services import get_sessions

router = APIRouter(prefix="/api/policies", tags=["policies"])


@router.get("")
def all_policies(sessions=Depends(get_sessions)) -> list[dict]:
    return [p.as_dict() for p in list_policies(sessions)]


@router.post("", status_code=201, dependencies=[Depends(require_operator)])
def add_policy(body: PolicyRegister, sessions=Depends(get_sessions)) -> dict:
    """Register an export folder (``tactilab export`` output) as a policy."""
    return register_policy(sessions, body.export_dir, name=body.name).as_dict()


@router.get("/{policy_id}")
def one_policy(policy_id: int, sessions=Depends(get_sessions)) -> dict:
    return get_policy(sessions, policy_id).as_dict()
