"""ORM models of the metadata database. API schemas live elsewhere (app/schemas)."""

from __future__ import annotations

import datetime as dt
import enum

from sqlalchemy import JSON, Boolean, DateTime, Float, ForeignKey, Integer, String, Text
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship


class Base(DeclarativeBase):
    pass


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


def iso_utc(value: dt.datetime | None) -> str:
    """ISO 8601 with the UTC offset; SQLite hands stored times back without their zone."""
    if value is None:
        return ""
    if value.tzinfo is None:
        value = value.replace(tzinfo=dt.timezone.utc)
    return value.isoformat()


class DemoStatus(str, enum.Enum):
    RECORDING = "recording"
    COMPLETE = "complete"
    INCOMPLETE = "incomplete"
    """The process died while recording; readable up to its last flushed chunk."""
    DISCARDED = "discarded"


class DatasetRow(Base):
    __tablename__ = "datasets"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(128), unique=True, index=True)
    description: Mapped[str] = mapped_column(Text, default="")
    robot_backend: Mapped[str] = mapped_column(String(32), default="sim")
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    demos: Mapped[list["DemoRow"]] = relationship(back_populates="dataset", cascade="all, delete-orphan")


class DemoRow(Base):
    """One demonstration: its pose label, what really happened, and where its episode lives."""

    __tablename__ = "demos"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    dataset_id: Mapped[int] = mapped_column(ForeignKey("datasets.id"), index=True)
    coverage_class_mm: Mapped[float] = mapped_column(Float)
    angle_class_deg: Mapped[float] = mapped_column(Float)
    true_coverage_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    true_angle_deg: Mapped[float | None] = mapped_column(Float, nullable=True)
    outcome: Mapped[str | None] = mapped_column(String(32), nullable=True)
    duration_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    frame_counts: Mapped[dict] = mapped_column(JSON, default=dict)
    status: Mapped[str] = mapped_column(String(16), default=DemoStatus.RECORDING.value, index=True)
    seed: Mapped[int | None] = mapped_column(Integer, nullable=True)
    operator_note: Mapped[str] = mapped_column(Text, default="")
    episode_path: Mapped[str] = mapped_column(String(512))
    """Relative to the data folder."""
    plan_key: Mapped[str | None] = mapped_column(String(64), nullable=True, index=True)
    """Slot of a collection plan this demo fills (``thesis:017``). At most one
    complete demo per slot and dataset (enforced by the collector), so resuming never duplicates."""
    recorder_pid: Mapped[int | None] = mapped_column(Integer, nullable=True)
    """Process that writes the episode while ``recording``; crash recovery leaves a live one alone."""
    events: Mapped[dict] = mapped_column(JSON, default=dict)
    """First contact / ignition / break times (s)."""
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    dataset: Mapped[DatasetRow] = relationship(back_populates="demos")


class PolicyRow(Base):
    """An exported policy the trial runner can load (one sensor combination)."""

    __tablename__ = "policies"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(128), unique=True, index=True)
    sensors: Mapped[list] = mapped_column(JSON)
    preset: Mapped[str] = mapped_column(String(32))
    dataset: Mapped[str | None] = mapped_column(String(128), nullable=True)
    run_dir: Mapped[str | None] = mapped_column(String(512), nullable=True)
    export_dir: Mapped[str] = mapped_column(String(512))
    metrics: Mapped[dict] = mapped_column(JSON, default=dict)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class JobRow(Base):
    """A background training job; its live state is in the run folder's status.json."""

    __tablename__ = "jobs"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    kind: Mapped[str] = mapped_column(String(16), default="train")
    run_dir: Mapped[str] = mapped_column(String(512))
    config: Mapped[dict] = mapped_column(JSON, default=dict)
    policy_id: Mapped[int | None] = mapped_column(ForeignKey("policies.id"), nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class CampaignRow(Base):
    """A batch of trials: one policy × poses × N trials, optionally with one perturbation type."""

    __tablename__ = "campaigns"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    policy_id: Mapped[int] = mapped_column(ForeignKey("policies.id"), index=True)
    name: Mapped[str] = mapped_column(String(128), default="")
    plan: Mapped[dict] = mapped_column(JSON, default=dict)
    state: Mapped[str] = mapped_column(String(16), default="running")
    """``running``, ``complete``, ``cancelled``, ``stopped`` (e-stop), ``failed``, or ``interrupted``
    (its process died; resumable like ``cancelled`` and ``stopped``)."""
    owner_pid: Mapped[int | None] = mapped_column(Integer, nullable=True)
    """Process running it while ``running``; start-up recovery interrupts it once that process is gone."""
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class TrialRow(Base):
    """One trial of a policy at a labelled match pose.

    ``outcome`` is the simulator's automatic classification (None on hardware);
    ``operator_outcome`` what the operator logged; ``result`` the one that counts
    (operator over automatic). ``artifact_path`` (relative to the data folder) holds
    the arrays: per-inference timing and latents, predicted and executed trajectories.
    """

    __tablename__ = "trials"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    policy_id: Mapped[int] = mapped_column(ForeignKey("policies.id"), index=True)
    campaign_id: Mapped[int | None] = mapped_column(ForeignKey("campaigns.id"), nullable=True, index=True)
    coverage_class_mm: Mapped[float] = mapped_column(Float)
    angle_class_deg: Mapped[float] = mapped_column(Float)
    seed: Mapped[int] = mapped_column(Integer, default=0)
    status: Mapped[str] = mapped_column(String(16), default="running", index=True)
    outcome: Mapped[str | None] = mapped_column(String(32), nullable=True)
    operator_outcome: Mapped[str | None] = mapped_column(String(32), nullable=True)
    operator_note: Mapped[str] = mapped_column(Text, default="")
    success: Mapped[bool | None] = mapped_column(Boolean, nullable=True)
    true_coverage_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    true_angle_deg: Mapped[float | None] = mapped_column(Float, nullable=True)
    events: Mapped[dict] = mapped_column(JSON, default=dict)
    timing: Mapped[dict] = mapped_column(JSON, default=dict)
    perturbation_kind: Mapped[str | None] = mapped_column(String(16), nullable=True)
    artifact_path: Mapped[str | None] = mapped_column(String(512), nullable=True)
    plan_key: Mapped[str | None] = mapped_column(String(64), nullable=True, index=True)
    owner_pid: Mapped[int | None] = mapped_column(Integer, nullable=True)
    """Process running it while ``running`` (``interrupted`` once that process is gone)."""
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    perturbations: Mapped[list["PerturbationRow"]] = relationship(back_populates="trial", cascade="all, delete-orphan")


class OutcomeLogRow(Base):
    """One operator verdict on a trial, never changed or deleted; the trial's effective
    operator outcome is its latest row (highest id), mirrored in ``TrialRow.operator_outcome``."""

    __tablename__ = "outcome_log"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id"), index=True)
    outcome: Mapped[str] = mapped_column(String(32))
    note: Mapped[str] = mapped_column(Text, default="")
    source: Mapped[str] = mapped_column(String(32), default="api")
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class PerturbationRow(Base):
    """A perturbation applied (sim) or logged (hardware / other programs) during a trial."""

    __tablename__ = "perturbations"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id"), index=True)
    kind: Mapped[str] = mapped_column(String(16))
    start_s: Mapped[float] = mapped_column(Float)
    duration_s: Mapped[float] = mapped_column(Float)
    magnitude: Mapped[float] = mapped_column(Float, default=0.0)
    source: Mapped[str] = mapped_column(String(16), default="api")
    applied: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    trial: Mapped[TrialRow] = relationship(back_populates="perturbations")


class AnalysisCacheRow(Base):
    """Results computed on request (pose-recovery matrices), keyed by what they depend on."""

    __tablename__ = "analysis_cache"

    key: Mapped[str] = mapped_column(String(256), primary_key=True)
    value: Mapped[dict] = mapped_column(JSON)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
