"""Trials, campaigns and perturbations in the database; trial arrays in ``<data>/trials/``.

Each function is one transaction: a bad request raises before anything is written.
"""

from __future__ import annotations

import io
import math
import os
from pathlib import Path

import numpy as np
from sqlalchemy import case, func, select
from sqlalchemy.orm import sessionmaker

from tactilab.backend.demos.catalog import validate_pose_label
from tactilab.backend.errors import Invalid, NotFound
from tactilab.backend.storage.models import CampaignRow, OutcomeLogRow, PerturbationRow, PolicyRow, TrialRow, iso_utc
from tactilab.backend.training.policies import UnknownPolicy
from tactilab.robot.sim.outcome import FAILURE_MODES
from tactilab.robot.sim.perturbation import PerturbationKind

OPERATOR_OUTCOMES = ("success",) + tuple(o.value for o in FAILURE_MODES)
"""What an operator can log: success or one failure mode."""
PERTURBATION_KINDS = tuple(k.value for k in PerturbationKind)


class UnknownTrial(NotFound):
    """No trial with that id (HTTP 404)."""


def trial_dict(row: TrialRow, with_perturbations: bool = True) -> dict:
    """JSON-ready view of a trial row."""
    d = {
        "id": row.id,
        "policy_id": row.policy_id,
        "campaign_id": row.campaign_id,
        "coverage_mm": row.coverage_class_mm,
        "angle_deg": row.angle_class_deg,
        "seed": row.seed,
        "status": row.status,
        "outcome": row.outcome,
        "operator_outcome": row.operator_outcome,
        "operator_note": row.operator_note,
        "success": row.success,
        "true_coverage_mm": row.true_coverage_mm,
        "true_angle_deg": row.true_angle_deg,
        "events": row.events or {},
        "timing": row.timing or {},
        "perturbation_kind": row.perturbation_kind,
        "has_artifact": row.artifact_path is not None,
        "created_at": iso_utc(row.created_at),
    }
    if with_perturbations:
        d["perturbations"] = [perturbation_dict(p) for p in row.perturbations]
    return d


def perturbation_dict(p: PerturbationRow) -> dict:
    return {
        "id": p.id,
        "trial_id": p.trial_id,
        "kind": p.kind,
        "start_s": p.start_s,
        "duration_s": p.duration_s,
        "magnitude": p.magnitude,
        "source": p.source,
        "applied": p.applied,
    }


def create_trial(
    sessions: sessionmaker,
    policy_id: int,
    coverage_mm: float,
    angle_deg: float,
    seed: int,
    campaign_id: int | None = None,
    perturbation_kind: str | None = None,
    plan_key: str | None = None,
) -> int:
    """Insert a ``running`` trial; raises UnknownPoseLabel / UnknownPolicy first."""
    validate_pose_label(coverage_mm, angle_deg)
    with sessions() as session, session.begin():
        if session.get(PolicyRow, policy_id) is None:
            raise UnknownPolicy(f"no policy {policy_id}")
        row = TrialRow(
            policy_id=policy_id,
            campaign_id=campaign_id,
            coverage_class_mm=coverage_mm,
            angle_class_deg=angle_deg,
            seed=seed,
            perturbation_kind=perturbation_kind,
            plan_key=plan_key,
            owner_pid=os.getpid(),
        )
        session.add(row)
        session.flush()
        return row.id


def save_artifact(data_dir: Path, trial_id: int, arrays: dict[str, np.ndarray]) -> str:
    """Write the trial's arrays atomically; returns the path relative to ``data_dir``."""
    rel = Path("trials") / f"trial_{trial_id:06d}.npz"
    path = Path(data_dir) / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(buf.getvalue())
    os.replace(tmp, path)
    return str(rel)


def load_artifact(data_dir: Path, sessions: sessionmaker, trial_id: int) -> dict[str, np.ndarray]:
    """The arrays of a finished trial (UnknownTrial / FileNotFoundError)."""
    with sessions() as session:
        row = session.get(TrialRow, trial_id)
        if row is None:
            raise UnknownTrial(f"no trial {trial_id}")
        rel = row.artifact_path
    if rel is None:
        raise NotFound(f"trial {trial_id} has no stored arrays")
    with np.load(Path(data_dir) / rel) as z:
        return {k: z[k] for k in z.files}


def finish_trial(sessions: sessionmaker, trial_id: int, summary: dict, artifact_path: str | None) -> dict:
    """Store a finished trial's outcome (from :meth:`TrialRecording.summary`) and applied perturbations."""
    with sessions() as session, session.begin():
        row = session.get(TrialRow, trial_id)
        if row is None:
            raise UnknownTrial(f"no trial {trial_id}")
        row.status = "stopped" if summary.get("stopped_early") else "complete"
        row.outcome = summary["outcome"]
        if row.operator_outcome is None:
            decided = summary["success"] is not None and not summary.get("stopped_early")  # hardware: the operator decides
            row.success = bool(summary["success"]) if decided else None
        row.true_coverage_mm = summary.get("true_coverage_mm")
        row.true_angle_deg = summary.get("true_angle_deg")
        row.events = {
            k: summary.get(k) for k in ("first_contact_t_s", "ignition_t_s", "break_t_s", "end_t_s", "safety_reason", "stroke")
        }
        row.timing = {
            "median_ms": summary.get("median_timing_ms", {}),
            "inferences": summary.get("inferences"),
            "wall_s": summary.get("wall_s"),
        }
        row.artifact_path = artifact_path
        logged = {(p.kind, round(p.start_s, 3)) for p in row.perturbations}
        for p in summary.get("perturbations", []):
            start = p.get("start_t_s")
            if p.get("skipped") or start is None or (p["kind"], round(start, 3)) in logged:
                continue
            row.perturbations.append(
                PerturbationRow(
                    kind=p["kind"],
                    start_s=start,
                    duration_s=p["duration_s"],
                    magnitude=p["magnitude"],
                    source="schedule",
                    applied=True,
                )
            )
        session.flush()
        return trial_dict(row)


def fail_trial(sessions: sessionmaker, trial_id: int, message: str, status: str = "failed") -> None:
    """End a trial that produced no outcome (``failed``, or ``cancelled`` before it ran); ``message`` joins its note."""
    with sessions() as session, session.begin():
        row = session.get(TrialRow, trial_id)
        if row is not None:
            row.status = status
            row.operator_note = (row.operator_note + "\n" if row.operator_note else "") + message


def get_trial(sessions: sessionmaker, trial_id: int) -> dict:
    with sessions() as session:
        row = session.get(TrialRow, trial_id)
        if row is None:
            raise UnknownTrial(f"no trial {trial_id}")
        return trial_dict(row)


def list_trials(
    sessions: sessionmaker, policy_id: int | None = None, campaign_id: int | None = None, limit: int = 200, offset: int = 0
) -> list[dict]:
    q = select(TrialRow).order_by(TrialRow.id.desc()).limit(limit).offset(offset)
    if policy_id is not None:
        q = q.where(TrialRow.policy_id == policy_id)
    if campaign_id is not None:
        q = q.where(TrialRow.campaign_id == campaign_id)
    with sessions() as session:
        return [trial_dict(r, with_perturbations=False) for r in session.scalars(q)]


def log_outcome(sessions: sessionmaker, trial_id: int, outcome: str, note: str = "", source: str = "api") -> dict:
    """Append the operator's verdict to the trial's outcome log; the latest verdict is the trial's
    effective operator outcome and overrides the automatic one in every tally.

    Returns the trial (with the effective outcome) and ``logged``: the row just appended."""
    if outcome not in OPERATOR_OUTCOMES:
        raise Invalid(f"outcome must be one of {', '.join(OPERATOR_OUTCOMES)}, got {outcome!r}", field="outcome")
    with sessions() as session, session.begin():
        row = session.get(TrialRow, trial_id)
        if row is None:
            raise UnknownTrial(f"no trial {trial_id}")
        entry = OutcomeLogRow(trial_id=trial_id, outcome=outcome, note=note, source=source)
        session.add(entry)
        session.flush()
        # The write lock is held from the insert to the commit, so the highest id is the latest verdict.
        # The trial was read before the lock (pysqlite begins at the first write): read it again under
        # the lock, or a stale value equal to the latest verdict would skip the UPDATE and keep another's.
        session.refresh(row)
        latest = session.scalars(
            select(OutcomeLogRow).where(OutcomeLogRow.trial_id == trial_id).order_by(OutcomeLogRow.id.desc()).limit(1)
        ).one()
        row.operator_outcome = latest.outcome
        row.success = latest.outcome == "success"
        if latest.note:
            row.operator_note = latest.note
        session.flush()
        return trial_dict(row, with_perturbations=False) | {"logged": outcome_entry_dict(entry)}


def outcome_entry_dict(entry: OutcomeLogRow) -> dict:
    return {
        "id": entry.id,
        "trial_id": entry.trial_id,
        "outcome": entry.outcome,
        "note": entry.note,
        "source": entry.source,
        "at": iso_utc(entry.created_at),
    }


def outcome_log(sessions: sessionmaker, trial_id: int) -> list[dict]:
    """Every verdict logged on the trial, oldest first (404 for an unknown trial)."""
    with sessions() as session:
        if session.get(TrialRow, trial_id) is None:
            raise UnknownTrial(f"no trial {trial_id}")
        rows = session.scalars(select(OutcomeLogRow).where(OutcomeLogRow.trial_id == trial_id).order_by(OutcomeLogRow.id))
        return [outcome_entry_dict(r) for r in rows]


def log_perturbation(
    sessions: sessionmaker,
    trial_id: int,
    kind: str,
    start_s: float,
    duration_s: float,
    magnitude: float,
    source: str = "api",
    applied: bool = False,
) -> dict:
    """Store a perturbation at ``start_s`` s of the trial's clock (finite, ≥ 0)."""
    if kind not in PERTURBATION_KINDS:
        raise Invalid(f"type must be one of {', '.join(PERTURBATION_KINDS)}, got {kind!r}", field="type")
    if not (math.isfinite(start_s) and start_s >= 0.0):
        raise Invalid(f"start must be a finite time >= 0 s on the trial's clock, got {start_s!r}", field="start")
    with sessions() as session, session.begin():
        row = session.get(TrialRow, trial_id)
        if row is None:
            raise UnknownTrial(f"no trial {trial_id}")
        p = PerturbationRow(
            trial_id=trial_id,
            kind=kind,
            start_s=start_s,
            duration_s=duration_s,
            magnitude=magnitude,
            source=source,
            applied=applied,
        )
        session.add(p)
        session.flush()
        return perturbation_dict(p)


def tallies(sessions: sessionmaker, campaign_id: int | None = None) -> list[dict]:
    """Success per policy × pose over decided trials (``success`` not null)."""
    q = (
        select(
            TrialRow.policy_id,
            TrialRow.perturbation_kind,
            TrialRow.coverage_class_mm,
            TrialRow.angle_class_deg,
            func.count(),
            func.sum(case((TrialRow.success.is_(True), 1), else_=0)),
        )
        .where(TrialRow.success.is_not(None))
        .group_by(TrialRow.policy_id, TrialRow.perturbation_kind, TrialRow.coverage_class_mm, TrialRow.angle_class_deg)
    )
    if campaign_id is not None:
        q = q.where(TrialRow.campaign_id == campaign_id)
    with sessions() as session:
        return [
            {
                "policy_id": pid,
                "perturbation": kind,
                "coverage_mm": c,
                "angle_deg": a,
                "n": int(n),
                "successes": int(s or 0),
                "rate": (s or 0) / n if n else None,
            }
            for pid, kind, c, a, n, s in session.execute(q)
        ]


def create_campaign(sessions: sessionmaker, policy_id: int, plan: dict, name: str = "") -> int:
    with sessions() as session, session.begin():
        if session.get(PolicyRow, policy_id) is None:
            raise UnknownPolicy(f"no policy {policy_id}")
        row = CampaignRow(policy_id=policy_id, plan=plan, name=name, owner_pid=os.getpid())
        session.add(row)
        session.flush()
        return row.id


def set_campaign_state(sessions: sessionmaker, campaign_id: int, state: str) -> None:
    """``running`` takes ownership for this process; any other state ends it."""
    with sessions() as session, session.begin():
        row = session.get(CampaignRow, campaign_id)
        if row is not None:
            row.state = state
            row.owner_pid = os.getpid() if state == "running" else None


def campaign_dict(row: CampaignRow, done: int, complete: int) -> dict:
    plan = row.plan or {}
    return {
        "id": row.id,
        "policy_id": row.policy_id,
        "name": row.name,
        "plan": plan,
        "state": row.state,
        "trials_done": done,
        "trials_complete": complete,
        "trials_planned": len(plan.get("poses", [])) * int(plan.get("trials_per_pose", 0)),
        "resumable": row.state not in ("running", "complete"),
        "created_at": iso_utc(row.created_at),
    }


def _campaign_counts(session, where=()) -> tuple[dict, dict]:
    done = dict(
        session.execute(
            select(TrialRow.campaign_id, func.count()).where(TrialRow.status != "running", *where).group_by(TrialRow.campaign_id)
        ).all()
    )
    complete = dict(
        session.execute(
            select(TrialRow.campaign_id, func.count(func.distinct(TrialRow.plan_key)))
            .where(TrialRow.status == "complete", *where)
            .group_by(TrialRow.campaign_id)
        ).all()
    )
    return done, complete


def list_campaigns(sessions: sessionmaker) -> list[dict]:
    """Every campaign, newest first, with how many of its planned trials are done and complete."""
    with sessions() as session:
        rows = session.scalars(select(CampaignRow).order_by(CampaignRow.id.desc())).all()
        done, complete = _campaign_counts(session)
        return [campaign_dict(r, int(done.get(r.id, 0)), int(complete.get(r.id, 0))) for r in rows]


def get_campaign(sessions: sessionmaker, campaign_id: int) -> dict:
    with sessions() as session:
        row = session.get(CampaignRow, campaign_id)
        if row is None:
            raise NotFound(f"no campaign {campaign_id}")
        done, complete = _campaign_counts(session, (TrialRow.campaign_id == campaign_id,))
        return campaign_dict(row, int(done.get(row.id, 0)), int(complete.get(row.id, 0)))
