"""Study plans: what the sensor-combination study of thesis chapter 6 runs, at three sizes.

The thesis plan keeps the thesis' protocol (108 demos of Table 5.1, the 84/24 split, the five
combinations, 18 poses × 20 trials with grasp error) and departs from it in three measured places,
each the answer to a closed-loop failure of the plain recipe (0 % over 36 trials per variant):

- the demonstrations are jostled (``thesis-jostled``: a few force pushes on the arm during each
  approach, :mod:`tactilab.robot.sim.jostle`), so the data shows the way back from the states a
  policy's own errors lead to (DART);
- training drops each demo after 0.5 s past its last contact (the retreat looks like the start) and
  puts 2 mm of per-step noise on the observed EE positions, so the policy cannot steer by its own
  velocity (a stall at the standoff otherwise);
- 80 epochs of the cpu preset instead of its 16 (the thesis trains 2000 on a GPU).

The fast plan keeps the same protocol, demonstrations and evaluation and trains the ``cpu-fast``
recipe instead (flow head, batch 32, 20 epochs: ≈ 11 min per policy instead of 55–90), two seeds
per combination, exported with the TorchScript exporter (seconds instead of minutes). The tiny plan
runs the same machinery in about two minutes (tests).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

from tactilab.backend.demos.collection import PLANS as COLLECTION_PLANS
from tactilab.policy.model.presets import get_preset
from tactilab.robot.sim.cell import THESIS_POSES, MatchPose

MAX_SCREEN_CANDIDATES = 8
"""Most candidate training seeds per study seed (each costs ``screen_epochs`` of training)."""

THESIS_COMBINATIONS = (
    ("realsense", "gelsight", "evetac"),
    ("realsense", "gelsight"),
    ("realsense", "evetac"),
    ("gelsight", "evetac"),
    ("realsense",),
)
"""The five sensor combinations of thesis §5.4.1, in its order."""


@dataclass(frozen=True)
class StudyPlan:
    """Every number of one study. ``train_epochs`` / ``train_max_steps``: None = the preset's."""

    name: str
    collection_plan: str
    combinations: tuple[tuple[str, ...], ...]
    eval_poses: tuple[MatchPose, ...]
    eval_trials_per_pose: int
    robustness_trials: int
    """Trials per combination and perturbation type (spread over the poses)."""
    perturbations: tuple[str, ...] = ("force", "visual", "tactile")
    preset: str = "cpu"
    train_epochs: int | None = None
    train_max_steps: int | None = None
    train_split: str = "auto"
    preset_overrides: dict = field(default_factory=dict)
    pose_recovery: bool = True
    trial_time_limit_s: float = 14.0
    workers: int = 2
    """Trial worker processes (and collection workers)."""
    train_options: dict = field(default_factory=dict)
    """Further :class:`~tactilab.policy.train.trainer.TrainConfig` fields of every training run
    (e.g. ``trim_after_contact_s``, ``ee_pose_noise_m``)."""
    rollout_options: dict = field(default_factory=dict)
    """Further :class:`~tactilab.backend.trials.rollout.RolloutConfig` fields of every trial
    (e.g. ``ensemble_decay``)."""
    seeds: int = 1
    """Training runs per combination (seeds 0..seeds−1), each evaluated on the full pose grid:
    one training run is not a result (three runs of one recipe lit 59–73 %)."""
    head: str | None = None
    """Action head of every policy (``"ddpm"`` or ``"flow"``, see the presets); None: the preset's."""
    exporter: str = "dynamo"
    """torch.onnx exporter of the policies (``"torchscript"``: 3–4× faster to export, same parity gate)."""
    latency_eval: bool = True
    """Run the evaluation trials of the seed-0 policy again with its own measured inference
    latency (the chunk arrives that late, its first points skipped), beside zero latency."""
    dataset: str | None = None
    """Train on this recorded dataset (e.g. ``study-<other study>``: compare recipes on the same
    demonstrations) instead of collecting ``study-<name>``; None: collect."""
    screen_candidates: int = 1
    """Training seeds tried for each study seed (1: no screen). Each candidate trains ``screen_epochs``
    of the full schedule; the one with the lowest held-out action score (mm + deg, the score that
    keeps ``best.pt``) goes on to the end, the others stop there (:mod:`.screen`)."""
    screen_epochs: int = 12
    """Epoch of the screen (< the run's epochs when ``screen_candidates`` > 1)."""

    def __post_init__(self):
        if int(self.seeds) != self.seeds or not 1 <= self.seeds <= 16:
            raise ValueError(f"seeds must be an integer 1..16, got {self.seeds!r}")
        if int(self.screen_candidates) != self.screen_candidates or not 1 <= self.screen_candidates <= MAX_SCREEN_CANDIDATES:
            raise ValueError(f"screen_candidates must be an integer 1..{MAX_SCREEN_CANDIDATES}, got {self.screen_candidates!r}")
        if int(self.screen_epochs) != self.screen_epochs or self.screen_epochs < 1:
            raise ValueError(f"screen_epochs must be an integer >= 1, got {self.screen_epochs!r}")
        if self.collection_plan not in COLLECTION_PLANS:
            known = ", ".join(sorted(COLLECTION_PLANS))
            raise ValueError(f"unknown collection plan {self.collection_plan!r}; known plans: {known}")
        # unknown preset, unknown field or bad value → ValueError now, before any stage runs
        preset = get_preset(self.preset).replace(**self.train_overrides())
        epochs = self.train_epochs or preset.epochs
        if self.screen_candidates > 1 and self.train_max_steps is None and self.screen_epochs >= epochs:
            raise ValueError(f"screen_epochs ({self.screen_epochs}) must be below the training epochs ({epochs})")
        from tactilab.backend.trials.rollout import RolloutConfig
        from tactilab.policy.train.config import TrainConfig
        from tactilab.policy.train.cpu_kernels import check_cpu_kernels

        unknown = sorted(set(self.train_options) - {f.name for f in fields(TrainConfig)})
        if unknown:
            raise ValueError(f"train_options: unknown TrainConfig field(s) {unknown}")
        check_cpu_kernels(self.train_options.get("cpu_kernels", "default"))

        try:
            RolloutConfig(**self.rollout_options)
        except TypeError as exc:
            raise ValueError(f"rollout_options: {exc}") from None

    def as_dict(self) -> dict:
        return {
            "name": self.name,
            "collection_plan": self.collection_plan,
            "combinations": [list(c) for c in self.combinations],
            "eval_poses": [[p.coverage_mm, p.angle_deg] for p in self.eval_poses],
            "eval_trials_per_pose": self.eval_trials_per_pose,
            "robustness_trials": self.robustness_trials,
            "perturbations": list(self.perturbations),
            "preset": self.preset,
            "train_epochs": self.train_epochs,
            "train_max_steps": self.train_max_steps,
            "preset_overrides": dict(self.preset_overrides),
            "trial_time_limit_s": self.trial_time_limit_s,
            "workers": self.workers,
            "train_options": dict(self.train_options),
            "rollout_options": dict(self.rollout_options),
            "seeds": self.seeds,
            "head": self.head,
            "latency_eval": self.latency_eval,
            "exporter": self.exporter,
            "dataset": self.dataset,
            "screen_candidates": self.screen_candidates,
            "screen_epochs": self.screen_epochs,
        }

    def dataset_of(self, study: str) -> str:
        """The recorded dataset study ``study`` trains on: ``dataset`` if set, else its own ``study-<study>``."""
        return self.dataset or collected_dataset(study)

    def train_overrides(self) -> dict:
        """The preset fields every training run of the study changes (``preset_overrides`` + ``head``)."""
        return {**self.preset_overrides, **({"head": self.head} if self.head else {})}


def collected_dataset(study: str) -> str:
    """The dataset the collect stage of study ``study`` records into."""
    return f"study-{study}"


THESIS_TRAIN_EPOCHS = 80
"""Epochs per combination in the thesis study (cpu preset; 37 min for all three sensors when first measured,
55–90 min per combination in a later study on 2 cores)."""

THESIS_PLAN = StudyPlan(
    name="thesis",
    collection_plan="thesis-jostled",
    combinations=THESIS_COMBINATIONS,
    eval_poses=THESIS_POSES,
    eval_trials_per_pose=20,
    robustness_trials=20,
    train_epochs=THESIS_TRAIN_EPOCHS,
    train_options={"trim_after_contact_s": 0.5, "ee_pose_noise_m": 0.002},
)

FAST_PLAN = replace(
    THESIS_PLAN,
    name="fast",
    preset="cpu-fast",
    train_epochs=None,  # the preset's 20
    train_options={**THESIS_PLAN.train_options, "eval_every_epochs": 10},
    exporter="torchscript",
    seeds=2,
)
"""The thesis protocol (demos, combinations, poses, trials) with the fast recipe, two seeds per combination."""

STUDY_PLANS: dict[str, StudyPlan] = {
    "thesis": THESIS_PLAN,
    "fast": FAST_PLAN,
    "tiny": StudyPlan(
        name="tiny",
        collection_plan="tiny",
        combinations=(("gelsight", "evetac"), ("realsense",)),
        eval_poses=(MatchPose(14.0, -10.0), MatchPose(21.0, 20.0)),
        eval_trials_per_pose=2,
        robustness_trials=2,
        train_max_steps=3,
        train_split="none",
        trial_time_limit_s=3.0,
        exporter="torchscript",
    ),
}
