"""Reply bodies of the REST API (pydantic), as OpenAPI publishes them.

Each model types the keys a client relies on; ``extra="allow"`` keeps keys a service adds
later (a figure, a new counter) in the reply instead of silently dropping them.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class _Out(BaseModel):
    model_config = ConfigDict(extra="allow")


class Accepted(_Out):
    id: int
    status: str = "started"


class Health(_Out):
    status: str
    robot_backend: str
    stop_port: int | None = Field(None, description="loopback port of the stop channel: POST /api/robot/estop there")


class EStopState(_Out):
    latched: bool
    reason: str | None = None
    count: int = 0


class RobotStatus(_Out):
    activity: dict | None = Field(description="what runs now (kind, ref, started_at, progress); null when idle")
    estop: EStopState
    robot: dict | None = Field(description="joint positions (rad), EE pose (m), wrench (N, N·m) of the live cell")
    hardware: dict | None = None


class Demo(_Out):
    id: int
    dataset: str
    coverage_class_mm: float
    angle_class_deg: float
    true_coverage_mm: float | None = None
    true_angle_deg: float | None = None
    outcome: str | None = None
    duration_s: float | None = None
    frame_counts: dict[str, int]
    status: str
    seed: int | None = None
    operator_note: str = ""
    episode_path: str
    plan_key: str | None = None
    created_at: str


class ActiveRecording(_Out):
    active: dict | None


class JointPath(_Out):
    t_s: list[float]
    q_rad: list[list[float]]


class Timeline(_Out):
    demo: Demo
    streams: dict[str, list[float]] = Field(description="frame times (s) per image stream")
    joint_path: JointPath | None = None


class Replay(_Out):
    replaying: bool
    reason: str | None = None
    duration_s: float | None = None


class DatasetStats(_Out):
    dataset: str
    counts_grid: dict[str, dict[str, int]] = Field(description="complete demos per coverage (mm) × angle (degrees)")
    complete: int
    by_status: dict[str, int]
    success_rate: float | None = None
    success_grid: dict[str, dict[str, float | None]]
    duration_s: dict[str, float | None]


class Job(_Out):
    id: int
    kind: str
    run_dir: str
    dataset: str | None = None
    sensors: list[str] | None = None
    combo: str
    preset: str | None = None
    status: dict
    policy_id: int | None = None
    export: dict | None = None
    created_at: str


class Policy(_Out):
    id: int
    name: str
    sensors: list[str]
    combo: str
    preset: str
    dataset: str | None = None
    run_dir: str | None = None
    export_dir: str
    metrics: dict
    created_at: str


class Perturbation(_Out):
    id: int
    trial_id: int
    kind: str
    start_s: float
    duration_s: float
    magnitude: float
    source: str | None = None
    applied: bool


class Trial(_Out):
    id: int
    policy_id: int
    campaign_id: int | None = None
    coverage_mm: float
    angle_deg: float
    seed: int | None = None
    status: str
    outcome: str | None = None
    operator_outcome: str | None = None
    operator_note: str | None = None
    success: bool | None = None
    events: dict
    timing: dict
    perturbation_kind: str | None = None
    has_artifact: bool
    created_at: str
    perturbations: list[Perturbation] | None = None


class OutcomeEntry(_Out):
    """One operator verdict in a trial's append-only outcome log."""

    id: int
    trial_id: int
    outcome: str
    note: str = ""
    source: str
    at: str


class LoggedOutcome(Trial):
    """The trial with its effective outcome, and the log entry this verdict appended."""

    logged: OutcomeEntry


class Tally(_Out):
    policy_id: int
    perturbation: str | None = None
    coverage_mm: float
    angle_deg: float
    n: int
    successes: int
    rate: float | None = None
    ci95: list[float] | None = Field(default=None, description="Wilson 95 % interval of the rate (None at n = 0)")


class Campaign(_Out):
    id: int
    policy_id: int
    name: str | None = None
    plan: dict | None = None
    state: str
    trials_done: int
    created_at: str


class CampaignResumed(_Out):
    id: int
    missing: int = Field(description="trials still to run")
    status: str = "running"


class PoseRecoveryStatus(_Out):
    policy_id: int
    computed: bool


class Stopping(_Out):
    stopping: bool


class Cancelling(_Out):
    cancelling: bool


class Results(_Out):
    combos: dict = Field(description="per sensor combination: grid, mean, marginals, robustness")
    figures: dict = Field(description="Plotly figures of the results")


class Responsiveness(_Out):
    trial: Trial
    t_s: list[float]
    lambda_: dict[str, list[float]] = Field(alias="lambda", description="λ per modality at each inference time")
    figure: dict


class PoseRecovery(_Out):
    policy: Policy
    figure: dict


class Study(_Out):
    name: str
    plan: str | None = None
    running: bool
    running_in: str | None = None
    exit_code: int | None = None
    stages: dict[str, dict]
    current: str | None = None


class StudyReport(_Out):
    pass
