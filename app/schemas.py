"""Request and response bodies of the REST API (pydantic), separate from the ORM models.

Bad values are rejected here, so a 422 names the field and nothing is written.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from tactilab.robot.sim.cell import ANGLE_CLASSES_DEG, COVERAGE_CLASSES_MM

SensorName = Literal["realsense", "gelsight", "evetac"]
PerturbationType = Literal["force", "visual", "tactile"]
OperatorOutcome = Literal["success", "broken", "missed_strip", "no_contact", "weak_strike", "timeout", "safety_stop"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class PoseLabel(_Strict):
    coverage_mm: float = Field(description="coverage class (mm): 7, 14 or 21")
    angle_deg: float = Field(description="angle class (degrees): -20 … 30 in steps of 10")

    @field_validator("coverage_mm")
    @classmethod
    def _coverage(cls, v: float) -> float:
        if v not in COVERAGE_CLASSES_MM:
            raise ValueError(f"must be one of {', '.join(f'{c:g}' for c in COVERAGE_CLASSES_MM)}")
        return v

    @field_validator("angle_deg")
    @classmethod
    def _angle(cls, v: float) -> float:
        if v not in ANGLE_CLASSES_DEG:
            raise ValueError(f"must be one of {', '.join(f'{a:g}' for a in ANGLE_CLASSES_DEG)}")
        return v


class DemoStart(PoseLabel):
    dataset: str = Field(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    seed: int | None = Field(default=None, ge=0)
    note: str = Field(default="", max_length=2000)


class DemoStop(_Strict):
    outcome: Literal["lit", "broken", "missed_strip", "no_contact", "weak_strike", "timeout", "safety_stop"] | None = Field(
        default=None, description="the operator's label of a kinesthetic demonstration (hardware); the simulator classifies its own")


class TrainStart(_Strict):
    dataset: str = Field(min_length=1, max_length=128)
    sensors: list[SensorName] = Field(min_length=1, max_length=3)
    preset: Literal["cpu", "thesis"] = "cpu"
    epochs: int | None = Field(default=None, ge=1, le=10_000)
    max_steps: int | None = Field(default=None, ge=1)
    seed: int = Field(default=0, ge=0)
    preset_overrides: dict = Field(default_factory=dict)

    @field_validator("sensors")
    @classmethod
    def _unique(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v):
            raise ValueError("each sensor at most once")
        return v


class ExportStart(_Strict):
    name: str | None = Field(default=None, min_length=1, max_length=128)


class PolicyRegister(_Strict):
    export_dir: str = Field(min_length=1)
    name: str | None = Field(default=None, min_length=1, max_length=128)


class PerturbationIn(_Strict):
    type: PerturbationType
    start: float | None = Field(default=None, ge=0.0, description="trial time (s); default now")
    duration: float = Field(gt=0.0, le=30.0, description="s")
    magnitude: float = Field(default=0.0, ge=0.0, le=100.0, description="N for force / tactile, unused for visual")


class TrialStart(PoseLabel):
    policy_id: int = Field(ge=1)
    seed: int | None = Field(default=None, ge=0)
    perturbations: list[PerturbationIn] = Field(default_factory=list, max_length=20)


class CampaignStart(_Strict):
    policy_id: int = Field(ge=1)
    poses: list[PoseLabel] | None = Field(default=None, description="default: the 18 thesis poses")
    trials_per_pose: int = Field(default=20, ge=1, le=1000)
    perturbation: PerturbationType | None = None
    seed: int = Field(default=0, ge=0)
    workers: int = Field(default=2, ge=1, le=32)
    name: str = Field(default="", max_length=128)


class OutcomeIn(_Strict):
    outcome: OperatorOutcome
    note: str = Field(default="", max_length=2000)


class PoseRecoveryIn(_Strict):
    seed: int = Field(default=0, ge=0)
    n_pca: int = Field(default=1, ge=1, le=16)


class Accepted(BaseModel):
    id: int
    status: str = "started"
