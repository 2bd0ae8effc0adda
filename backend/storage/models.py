"""ORM models of the metadata database. API schemas live elsewhere (app/schemas)."""

from __future__ import annotations

import datetime as dt
import enum

from sqlalchemy import JSON, DateTime, Float, ForeignKey, Integer, String, Text
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship


class Base(DeclarativeBase):
    pass


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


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
