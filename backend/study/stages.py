"""The names of a study's stages (``train:RS-GS``, ``robust:RS-GS:force`` …), spelled in one place.

The runner records stages under these keys, the report reads trials and timings back by
them, and the Study page orders its table with :func:`stage_keys`.
"""

from __future__ import annotations

from dataclasses import dataclass

from tactilab.backend.study.plan import StudyPlan
from tactilab.backend.training.policies import combo_label


def combo_slug(sensors) -> str:
    """``("realsense", "gelsight")`` → ``RS-GS``: the combination's name in stage keys and folders."""
    return combo_label(sensors).replace("+", "-")


@dataclass(frozen=True)
class ComboStages:
    """The stage keys of one sensor combination and training seed: the single place they are spelled.

    Seed 0 keeps the keys of a one-seed study (``train:RS-GS``), so studies run before seeds
    existed still read back; seed 1 and up add ``~s<seed>`` (``train:RS-GS~s1``). Robustness,
    pose recovery and the latency evaluation run on the seed-0 policy only.
    """

    slug: str
    seed: int = 0

    @classmethod
    def of(cls, sensors, seed: int = 0) -> "ComboStages":
        return cls(combo_slug(sensors), int(seed))

    @property
    def tag(self) -> str:
        """The slug with the seed (``RS-GS``, ``RS-GS~s1``): stage keys and run folders."""
        return self.slug if self.seed == 0 else f"{self.slug}~s{self.seed}"

    @property
    def screen(self) -> str:
        """The candidate training seeds' first epochs, before ``train`` goes on with the best one."""
        return f"screen:{self.tag}"

    @property
    def train(self) -> str:
        return f"train:{self.tag}"

    @property
    def export(self) -> str:
        return f"export:{self.tag}"

    @property
    def eval(self) -> str:
        return f"eval:{self.tag}"

    @property
    def eval_latency(self) -> str:
        """The evaluation trials run again with the policy's own measured inference latency."""
        return f"eval_latency:{self.tag}"

    def robust(self, kind: str) -> str:
        return f"robust:{self.slug}:{kind}"

    @property
    def pose_recovery(self) -> str:
        return f"pose_recovery:{self.slug}"

    def in_order(self, plan: StudyPlan) -> list[str]:
        """This combination's (and seed's) stages in the order ``_run_stages`` works through them."""
        keys = ([self.screen] if plan.screen_candidates > 1 else []) + [self.train, self.export, self.eval]
        if self.seed:
            return keys
        keys += [self.eval_latency] if plan.latency_eval else []
        keys += [self.robust(kind) for kind in plan.perturbations]
        return keys + ([self.pose_recovery] if plan.pose_recovery else [])


def stage_keys(plan: StudyPlan) -> list[str]:
    """Every stage of ``plan`` in the order a full run works through them."""
    return ["collect"] + [
        key for sensors in plan.combinations for seed in range(plan.seeds) for key in ComboStages.of(sensors, seed).in_order(plan)
    ]
