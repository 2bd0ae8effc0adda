"""Collection plans and collecting a whole dataset of simulated demonstrations, resumably.

``thesis`` is the dataset of the thesis (Table 5.1: 108 demos, 8 per pose at
−20°/−10°, 5 elsewhere, 3 coverages × 6 angles) with fixed seeds; ``tiny`` is a
handful of demos for tests. Every plan item has a key (``thesis:017``); a
dataset holds at most one complete demo per key, so ``resume`` simply records
the keys that are missing.
"""

from __future__ import annotations

import os
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import sessionmaker

from tactilab.backend.demos.catalog import recover_interrupted, validate_dataset_name
from tactilab.backend.demos.recorder import DemoRequest, create_demo_row, finish_demo_row
from tactilab.backend.demos.sim_demonstration import DemoOutcome, record_sim_demonstration
from tactilab.backend.storage.models import DatasetRow, DemoRow, DemoStatus
from tactilab.robot.processes import exit_with_parent
from tactilab.robot.sim.cell import ANGLE_CLASSES_DEG, COVERAGE_CLASSES_MM, MatchPose, SimCellConfig, with_home_shift
from tactilab.robot.sim.demonstrator import EXPERT_VARIANTS, DemonstratorParams
from tactilab.robot.sim.jostle import JostleConfig

THESIS_SEED_BASE = 10_000


@dataclass(frozen=True)
class PlanItem:
    key: str
    pose: MatchPose
    seed: int
    jostle: JostleConfig | None = None
    """Pushes on the arm during the approach (DART-style), or None for undisturbed demos."""
    demonstrator: DemonstratorParams | None = None
    """The expert's ranges of choices; None: the defaults."""
    start_shift_m: tuple[float, float] | None = None
    """Start the arm this far (m) up the strip and away from the plate from the cell's home
    (:func:`~tactilab.robot.sim.cell.with_home_shift`); None: at home."""


def thesis_counts() -> dict[tuple[float, float], int]:
    """Demos per (coverage mm, angle deg) of thesis Table 5.1."""
    return {(c, a): (8 if a in (-20.0, -10.0) else 5) for c in COVERAGE_CLASSES_MM for a in ANGLE_CLASSES_DEG}


def thesis_plan() -> list[PlanItem]:
    items = []
    for (coverage, angle), count in thesis_counts().items():
        for _ in range(count):
            index = len(items)
            items.append(PlanItem(f"thesis:{index:03d}", MatchPose(coverage, angle), THESIS_SEED_BASE + index))
    return items


def tiny_plan() -> list[PlanItem]:
    """Three demos on two poses: enough for round trips and splits in tests."""
    poses = [MatchPose(14.0, -10.0), MatchPose(14.0, -10.0), MatchPose(21.0, 20.0)]
    return [PlanItem(f"tiny:{i:03d}", pose, 20_000 + i) for i, pose in enumerate(poses)]


def thesis_times_plan(repeats: int) -> Callable[[], list[PlanItem]]:
    """Table 5.1 ``repeats`` times over, each repeat with new seeds (the first is the thesis plan):
    the same pose distribution with more demonstrations, for data-scaling experiments."""

    def plan() -> list[PlanItem]:
        items = list(thesis_plan())
        for r in range(1, repeats):
            items += [
                PlanItem(f"thesis-x{repeats}:{r}:{i:03d}", item.pose, THESIS_SEED_BASE + 100_000 * r + i)
                for i, item in enumerate(thesis_plan())
            ]
        return items

    return plan


def thesis_jostled_plan(
    prefix: str = "thesis-jostled", demonstrator: DemonstratorParams | None = None, jostle: JostleConfig | None = None
) -> list[PlanItem]:
    """The thesis plan (same poses, seeds and expert choices) with the arm pushed during each approach
    (:mod:`tactilab.robot.sim.jostle`): demonstrations that also show how the expert gets back on track.
    ``demonstrator``: other ranges of the expert's choices (None: the defaults); ``jostle``: other
    pushes (None: :class:`JostleConfig` defaults); keys ``<prefix>:NNN``."""
    pushes = jostle or JostleConfig()
    return [PlanItem(f"{prefix}:{i:03d}", item.pose, item.seed, pushes, demonstrator) for i, item in enumerate(thesis_plan())]


def thesis_jostled_variant_plan(variant: str) -> Callable[[], list[PlanItem]]:
    """The jostled thesis plan with one named change of the expert's choices
    (:data:`~tactilab.robot.sim.demonstrator.EXPERT_VARIANTS`: ``wide`` touchdowns anywhere on the
    strip's lower half, ``long-press`` a 0.5–0.8 s press before the stroke, ``full-stroke`` the whole
    planned stroke even after ignition): weak-strike experiments."""
    params = EXPERT_VARIANTS[variant]
    return lambda: thesis_jostled_plan(f"thesis-jostled-{variant}", params)


RESTART_SHIFT_M = ((0.04, 0.11), (-0.03, 0.0))
"""Ranges (uniform, m) of the start shift up the strip and along the plate normal of ``thesis-jostled-restart``."""


def thesis_jostled_restart_plan() -> list[PlanItem]:
    """The jostled thesis plan with every third demonstration starting 4–11 cm up the strip and up to
    3 cm closer to the plate than home (``thesis-jostled-restart``), the match unlit: where policies
    go when they leave the approach (the lifted state that ends the trimmed demonstrations), so the
    data shows the way from there back to the standoff and the strike. Measured (one cpu-fast seed):
    21 of 90 lit against 35 — the drift to the lifted state went, hovering at the standoff and
    slams (24 broken) came instead (docs/results.md, "Where the policies go instead")."""
    items = thesis_jostled_plan("thesis-jostled-restart")
    for i, item in enumerate(items):
        if i % 3 == 2:
            rng = np.random.default_rng(np.random.SeedSequence(item.seed, spawn_key=(0x5E7,)))
            shift = tuple(float(rng.uniform(*r)) for r in RESTART_SHIFT_M)
            items[i] = replace(item, start_shift_m=shift)
    return items


APPROACH_JOSTLE = JostleConfig(approach_pushes=(1, 2))
"""The default pushes plus one or two along the strip during the slow approach, each ending at the
first contact (``thesis-jostled-approach``)."""


PLANS: dict[str, Callable[[], list[PlanItem]]] = {
    "thesis": thesis_plan,
    "tiny": tiny_plan,
    "thesis-x4": thesis_times_plan(4),
    "thesis-jostled": thesis_jostled_plan,
    "thesis-jostled-restart": thesis_jostled_restart_plan,
    "thesis-jostled-approach": lambda: thesis_jostled_plan("thesis-jostled-approach", jostle=APPROACH_JOSTLE),
    **{f"thesis-jostled-{variant}": thesis_jostled_variant_plan(variant) for variant in EXPERT_VARIANTS},
}


def plan_items(name: str) -> list[PlanItem]:
    try:
        return PLANS[name]()
    except KeyError:
        raise ValueError(f"unknown plan {name!r}; known: {', '.join(sorted(PLANS))}") from None


def _record_job(
    path: str,
    coverage_mm: float,
    angle_deg: float,
    seed: int,
    config: SimCellConfig | None,
    jostle: JostleConfig | None = None,
    demonstrator: DemonstratorParams | None = None,
    start_shift_m: tuple[float, float] | None = None,
) -> DemoOutcome:
    if start_shift_m is not None:
        config = with_home_shift(config or SimCellConfig(), *start_shift_m)
    return record_sim_demonstration(
        Path(path), MatchPose(coverage_mm, angle_deg), seed, config, jostle=jostle, demonstrator=demonstrator
    )


def collect(
    data_dir: Path,
    sessions: sessionmaker,
    dataset: str,
    plan: str,
    resume: bool = False,
    workers: int = 2,
    config: SimCellConfig | None = None,
    progress: Callable[[int, int, DemoOutcome | None], None] | None = None,
) -> dict:
    """Record every item of ``plan`` into ``dataset`` that it does not hold yet.

    Without ``resume`` a dataset that already holds demos of this plan is an
    error (nothing is recorded). Rows are created (``recording``) just before
    their job starts and finished when it returns, so a killed collection
    leaves at most ``workers`` rows to recover as ``incomplete``.
    """
    validate_dataset_name(dataset)
    items = plan_items(plan)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    recover_interrupted(sessions, data_dir)
    with sessions() as session:
        done_keys = set(
            session.scalars(
                select(DemoRow.plan_key)
                .join(DatasetRow)
                .where(DatasetRow.name == dataset, DemoRow.status == DemoStatus.COMPLETE.value, DemoRow.plan_key.is_not(None))
            )
        )
    done_keys &= {item.key for item in items}
    if done_keys and not resume:
        raise ValueError(
            f"dataset {dataset!r} already holds {len(done_keys)} demos of plan {plan!r}; pass --resume to continue it"
        )
    pending = [item for item in items if item.key not in done_keys]
    total, finished = len(items), len(done_keys)
    if progress:
        progress(finished, total, None)
    failures: list[str] = []
    running: dict[Future, int] = {}
    queue = list(pending)
    with ProcessPoolExecutor(max_workers=workers, initializer=exit_with_parent, initargs=(os.getpid(),)) as pool:
        while queue or running:
            while queue and len(running) < workers:
                item = queue.pop(0)
                request = DemoRequest(dataset, item.pose.coverage_mm, item.pose.angle_deg, item.seed, plan_key=item.key)
                demo_id, relpath, seed = create_demo_row(sessions, request)
                future = pool.submit(
                    _record_job,
                    str(Path(data_dir) / relpath),
                    item.pose.coverage_mm,
                    item.pose.angle_deg,
                    seed,
                    config,
                    item.jostle,
                    item.demonstrator,
                    item.start_shift_m,
                )
                running[future] = demo_id
            completed, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for future in completed:
                demo_id = running.pop(future)
                try:
                    outcome = future.result()
                except Exception as exc:  # recorded as incomplete, reported at the end
                    finish_demo_row(sessions, demo_id, None, DemoStatus.INCOMPLETE)
                    failures.append(f"demo {demo_id}: {exc}")
                    outcome = None
                else:
                    finish_demo_row(sessions, demo_id, outcome, DemoStatus.COMPLETE)
                finished += 1
                if progress:
                    progress(finished, total, outcome)
    if failures:
        raise RuntimeError(f"{len(failures)} demonstrations failed: " + "; ".join(failures[:3]))
    return {"dataset": dataset, "plan": plan, "recorded": len(pending), "already_present": len(done_keys), "total": total}
