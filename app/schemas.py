"""Request bodies of the REST API (pydantic), separate from the ORM models; replies are in ``responses``.

Bad values are rejected here, so a 422 names the field and nothing is written: every string
and list has a length limit, every integer fits SQLite's int64 (seeds far below), every
float is finite, and names that become folder names are safe folder names.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from tactilab.app.limits import INT64_MAX, MAX_SEED
from tactilab.backend.naming import MAX_NAME_CHARS, SAFE_NAME_PATTERN
from tactilab.backend.trials.campaign_run import MAX_CAMPAIGN_POSES, MAX_TRIALS_PER_POSE
from tactilab.robot.sim.cell import ANGLE_CLASSES_DEG, COVERAGE_CLASSES_MM

MAX_NOTE_CHARS = 2000
MAX_PATH_CHARS = 4096
"""A campaign lists each thesis pose at most a few times over; more is a mistake, not a plan."""
MAX_PRESET_OVERRIDES = 32

SensorName = Literal["realsense", "gelsight", "evetac"]
PerturbationType = Literal["force", "visual", "tactile"]
OperatorOutcome = Literal["success", "broken", "missed_strip", "no_contact", "weak_strike", "timeout", "safety_stop"]


class _Strict(BaseModel):
    # Strings are bounded even where a field forgets to say so; inf / NaN never pass.
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, str_max_length=MAX_PATH_CHARS)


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
    dataset: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    seed: int | None = Field(default=None, ge=0, le=MAX_SEED)
    note: str = Field(default="", max_length=MAX_NOTE_CHARS)


class DemoStop(_Strict):
    outcome: Literal["lit", "broken", "missed_strip", "no_contact", "weak_strike", "timeout", "safety_stop"] | None = Field(
        default=None,
        description="the operator's label of a kinesthetic demonstration (hardware); the simulator classifies its own",
    )


PresetValue = int | float | bool | str


class TrainStart(_Strict):
    dataset: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    sensors: list[SensorName] = Field(min_length=1, max_length=3)
    preset: Literal["cpu", "thesis"] = "cpu"
    epochs: int | None = Field(default=None, ge=1, le=10_000)
    max_steps: int | None = Field(default=None, ge=1, le=100_000_000)
    seed: int = Field(default=0, ge=0, le=MAX_SEED)
    preset_overrides: dict[str, PresetValue] = Field(
        default_factory=dict,
        max_length=MAX_PRESET_OVERRIDES,
        description="fields of the preset to change (names of PolicyPreset)",
    )

    @field_validator("preset_overrides")
    @classmethod
    def _bounded_values(cls, v: dict) -> dict:
        for key, value in v.items():
            if len(key) > 64:
                raise ValueError(f"field name longer than 64 characters: {key[:64]!r}…")
            if isinstance(value, int) and not isinstance(value, bool) and not -MAX_SEED <= value <= MAX_SEED:
                raise ValueError(f"{key}: {value} is out of range")
            if isinstance(value, str) and len(value) > 256:
                raise ValueError(f"{key}: value longer than 256 characters")
        return v

    @field_validator("sensors")
    @classmethod
    def _unique(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v):
            raise ValueError("each sensor at most once")
        return v


class ExportStart(_Strict):
    name: str | None = Field(
        default=None,
        min_length=1,
        max_length=MAX_NAME_CHARS,
        pattern=SAFE_NAME_PATTERN,
        description="policy name, also its export folder under the run",
    )


class PolicyRegister(_Strict):
    export_dir: str = Field(min_length=1, max_length=MAX_PATH_CHARS)
    name: str | None = Field(
        default=None,
        min_length=1,
        max_length=MAX_NAME_CHARS,
        pattern=SAFE_NAME_PATTERN,
        description="policy name (default from preset, sensors and folder)",
    )


class PerturbationIn(_Strict):
    type: PerturbationType
    start: float | None = Field(default=None, ge=0.0, le=3600.0, description="trial time (s); default now")
    duration: float = Field(gt=0.0, le=30.0, description="s")
    magnitude: float = Field(default=0.0, ge=0.0, le=100.0, description="N for force / tactile, unused for visual")


class TrialStart(PoseLabel):
    policy_id: int = Field(ge=1, le=INT64_MAX)
    seed: int | None = Field(default=None, ge=0, le=MAX_SEED)
    perturbations: list[PerturbationIn] = Field(default_factory=list, max_length=20)


class CampaignStart(_Strict):
    policy_id: int = Field(ge=1, le=INT64_MAX)
    poses: list[PoseLabel] | None = Field(
        default=None, min_length=1, max_length=MAX_CAMPAIGN_POSES, description="default: the 18 thesis poses"
    )
    trials_per_pose: int = Field(default=20, ge=1, le=MAX_TRIALS_PER_POSE)
    perturbation: PerturbationType | None = None
    seed: int = Field(default=0, ge=0, le=MAX_SEED)
    workers: int = Field(default=2, ge=1, le=32)
    name: str = Field(default="", max_length=MAX_NAME_CHARS)


class OutcomeIn(_Strict):
    outcome: OperatorOutcome
    note: str = Field(default="", max_length=MAX_NOTE_CHARS)


class PoseRecoveryIn(_Strict):
    seed: int = Field(default=0, ge=0, le=MAX_SEED)
    n_pca: int = Field(default=1, ge=1, le=16)


class StudyStart(_Strict):
    plan: Literal["thesis", "fast", "tiny"] = "thesis"
    name: str | None = Field(default=None, min_length=1, max_length=64, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    workers: int | None = Field(default=None, ge=1, le=32)
