"""Datasets and demos in the metadata database: labels, listing, statistics, crash recovery."""

from __future__ import annotations

import collections
import statistics
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from tactilab.backend.errors import Invalid, NotFound
from tactilab.backend.storage.models import DatasetRow, DemoRow, DemoStatus, iso_utc
from tactilab.policy.episodes.writer import EpisodeError, EpisodeReader, recover_episode
from tactilab.robot.processes import pid_alive
from tactilab.robot.sim.cell import ANGLE_CLASSES_DEG, COVERAGE_CLASSES_MM


class UnknownPoseLabel(Invalid):
    """A coverage/angle that is not one of the thesis' 3 × 6 classes."""


def validate_pose_label(coverage_mm: float, angle_deg: float) -> None:
    """Raise :class:`UnknownPoseLabel` unless the label is a thesis class (§5.2, Table 5.1)."""
    if coverage_mm not in COVERAGE_CLASSES_MM:
        raise UnknownPoseLabel(
            f"coverage {coverage_mm:g} mm is not a class; choose one of {', '.join(f'{c:g}' for c in COVERAGE_CLASSES_MM)} mm",
            field="coverage_mm",
        )
    if angle_deg not in ANGLE_CLASSES_DEG:
        raise UnknownPoseLabel(
            f"angle {angle_deg:g}° is not a class; choose one of {', '.join(f'{a:g}' for a in ANGLE_CLASSES_DEG)} degrees",
            field="angle_deg",
        )


def validate_dataset_name(name: str) -> None:
    """Dataset names become folder names: letters, digits, ``-``, ``_``, ``.``; 1–64 characters."""
    if not name or len(name) > 64 or not all(ch.isalnum() or ch in "-_." for ch in name) or name.startswith("."):
        raise Invalid(
            f"dataset name {name!r} must be 1-64 letters, digits, '-', '_' or '.' (not starting with '.')", field="dataset"
        )


def get_or_create_dataset(session: Session, name: str, robot_backend: str = "sim") -> DatasetRow:
    validate_dataset_name(name)
    row = session.scalar(select(DatasetRow).where(DatasetRow.name == name))
    if row is None:
        row = DatasetRow(name=name, robot_backend=robot_backend)
        session.add(row)
        session.flush()
    return row


def episode_relpath(dataset: str, demo_id: int) -> str:
    return f"datasets/{dataset}/episodes/{demo_id:06d}.zarr"


@dataclass(frozen=True)
class DemoSummary:
    """A demo row as plain data (what the CLI prints and the API returns)."""

    id: int
    dataset: str
    coverage_class_mm: float
    angle_class_deg: float
    true_coverage_mm: float | None
    true_angle_deg: float | None
    outcome: str | None
    duration_s: float | None
    frame_counts: dict
    status: str
    seed: int | None
    operator_note: str
    episode_path: str
    plan_key: str | None
    created_at: str

    @classmethod
    def of(cls, row: DemoRow) -> "DemoSummary":
        return cls(
            id=row.id,
            dataset=row.dataset.name,
            coverage_class_mm=row.coverage_class_mm,
            angle_class_deg=row.angle_class_deg,
            true_coverage_mm=row.true_coverage_mm,
            true_angle_deg=row.true_angle_deg,
            outcome=row.outcome,
            duration_s=row.duration_s,
            frame_counts=dict(row.frame_counts or {}),
            status=row.status,
            seed=row.seed,
            operator_note=row.operator_note,
            episode_path=row.episode_path,
            plan_key=row.plan_key,
            created_at=iso_utc(row.created_at),
        )

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def list_demos(sessions: sessionmaker, dataset: str | None = None) -> list[DemoSummary]:
    with sessions() as session:
        query = select(DemoRow).join(DatasetRow).order_by(DemoRow.id)
        if dataset is not None:
            query = query.where(DatasetRow.name == dataset)
        return [DemoSummary.of(row) for row in session.scalars(query)]


def dataset_stats(sessions: sessionmaker, dataset: str) -> dict:
    """The Table 5.1 grid of complete demos per pose, with durations and demonstrator success."""
    with sessions() as session:
        row = session.scalar(select(DatasetRow).where(DatasetRow.name == dataset))
        if row is None:
            raise NotFound(f"no dataset named {dataset!r}")
        demos = [DemoSummary.of(d) for d in row.demos]
    complete = [d for d in demos if d.status == DemoStatus.COMPLETE.value]
    grid = {f"{c:g}": {f"{a:g}": 0 for a in ANGLE_CLASSES_DEG} for c in COVERAGE_CLASSES_MM}
    success = collections.defaultdict(list)
    for d in complete:
        grid[f"{d.coverage_class_mm:g}"][f"{d.angle_class_deg:g}"] += 1
        success[(d.coverage_class_mm, d.angle_class_deg)].append(d.outcome == "lit")
    durations = [d.duration_s for d in complete if d.duration_s is not None]
    by_status = collections.Counter(d.status for d in demos)
    return {
        "dataset": dataset,
        "counts_grid": grid,
        "complete": len(complete),
        "by_status": dict(by_status),
        "success_rate": round(sum(d.outcome == "lit" for d in complete) / len(complete), 4) if complete else None,
        "success_grid": {
            f"{c:g}": {f"{a:g}": (round(sum(v) / len(v), 3) if (v := success.get((c, a))) else None) for a in ANGLE_CLASSES_DEG}
            for c in COVERAGE_CLASSES_MM
        },
        "duration_s": {
            "mean": round(statistics.fmean(durations), 3) if durations else None,
            "min": round(min(durations), 3) if durations else None,
            "max": round(max(durations), 3) if durations else None,
            "total": round(sum(durations), 1),
        },
    }


def recover_interrupted(sessions: sessionmaker, data_dir: Path) -> list[int]:
    """Demos left ``recording`` by a dead process: mark them ``incomplete`` (or ``complete``
    if their episode was in fact closed) with corrected frame counts. Returns their ids.

    A recording whose process is still alive (another CLI, the dashboard) is left alone.
    """
    recovered = []
    with sessions() as session, session.begin():
        for row in session.scalars(select(DemoRow).where(DemoRow.status == DemoStatus.RECORDING.value)):
            if pid_alive(row.recorder_pid):
                continue
            path = Path(data_dir) / row.episode_path
            try:
                reader = EpisodeReader(path)
                if reader.status == DemoStatus.COMPLETE.value:
                    row.status = DemoStatus.COMPLETE.value
                    row.frame_counts = dict(reader.frame_counts)
                else:
                    row.frame_counts = recover_episode(path)
                    row.status = DemoStatus.INCOMPLETE.value
            except EpisodeError:
                row.frame_counts = {}
                row.status = DemoStatus.INCOMPLETE.value
            recovered.append(row.id)
    return recovered
