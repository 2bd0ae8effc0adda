"""The trial stages of a study: each stage's trials keyed by ``plan_key`` in the database, so a
rerun runs only those without a finished row; rows a dead study process left ``running`` are marked
``failed`` when the study starts again."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Callable

from sqlalchemy import select
from sqlalchemy.orm import sessionmaker

from tactilab.backend.storage.models import TrialRow
from tactilab.backend.study.plan import StudyPlan
from tactilab.backend.trials import store
from tactilab.backend.trials.campaign import CampaignWorkers
from tactilab.backend.trials.rollout import RolloutConfig
from tactilab.robot.sim.cell import MatchPose

Progress = Callable[[str, dict], None]


def plan_key(study: str, stage: str, index: int) -> str:
    return f"study:{study}:{stage}:{index:05d}"


def mark_interrupted(sessions: sessionmaker, study: str) -> None:
    with sessions() as session, session.begin():
        for row in session.scalars(
            select(TrialRow).where(TrialRow.plan_key.like(f"study:{study}:%"), TrialRow.status == "running")
        ):
            row.status = "failed"
            row.operator_note = "interrupted (the study process died)"


def run_trials(
    data_dir: Path,
    sessions: sessionmaker,
    plan: StudyPlan,
    study: str,
    stage: str,
    policy_id: int,
    export_dir: str,
    jobs: list[tuple[MatchPose, int, str | None]],
    progress: Progress | None,
    latency_s: float = 0.0,
) -> dict:
    """Run the trials of ``stage`` that have no finished row (with ``latency_s`` of simulated
    inference latency); returns counts and the rate."""
    prefix = f"study:{study}:{stage}:"
    with sessions() as session:
        finished = set(
            session.scalars(select(TrialRow.plan_key).where(TrialRow.plan_key.like(prefix + "%"), TrialRow.status == "complete"))
        )
    todo = [(i, job) for i, job in enumerate(jobs) if plan_key(study, stage, i) not in finished]
    started = time.perf_counter()
    if todo:
        rollout = replace(
            RolloutConfig(), time_limit_s=plan.trial_time_limit_s, **{**plan.rollout_options, "latency_s": latency_s}
        )
        workers = CampaignWorkers(export_dir, data_dir, min(plan.workers, len(todo)), rollout, live_feed=False)
        try:
            for i, (pose, seed, kind) in todo:
                tid = store.create_trial(
                    sessions,
                    policy_id,
                    pose.coverage_mm,
                    pose.angle_deg,
                    seed,
                    perturbation_kind=kind,
                    plan_key=plan_key(study, stage, i),
                )
                workers.submit(tid, pose.coverage_mm, pose.angle_deg, seed, kind)
            done = [0]

            def counted(_state: str, _row) -> None:
                done[0] += 1
                if progress:
                    progress("trial", {"stage": stage, "done": done[0], "total": len(todo)})

            workers.record_results(sessions, on_result=counted)
        finally:
            workers.close()
    wall = time.perf_counter() - started
    with sessions() as session:
        rows = session.scalars(select(TrialRow).where(TrialRow.plan_key.like(prefix + "%"), TrialRow.status == "complete")).all()
        n, wins = len(rows), sum(bool(r.success) for r in rows)
    return {
        "trials": n,
        "successes": wins,
        "success_rate": wins / n if n else None,
        "ran_now": len(todo),
        "trials_per_hour": round(len(todo) / wall * 3600.0, 1) if todo and wall > 0 else None,
    }
