"""The names of a study's stages (``train:RS-GS``, ``robust:RS-GS:force`` …), spelled in one place.

The runner records stages under these keys, the report reads trials and timings back by
them, and the Study page orders its table with :func:`stage_keys`.
"""

from __future__ import annotations

from dataclasses import dataclass

from tactilab.backend.training.policies import combo_label
from tactilab.backend.study.plan import StudyPlan


def combo_slug(sensors) -> str:
    """``("realsense", "gelsight")`` → ``RS-GS``: the combination's name in stage keys and folders."""
    return combo_label(sensors).replace("+", "-")


@dataclass(frozen=True)
class ComboStages:
    """The stage keys of one sensor combination: the single place they are spelled."""

    slug: str

    @classmethod
    def of(cls, sensors) -> "ComboStages":
        return cls(combo_slug(sensors))

    @property
    def train(self) -> str:
        return f"train:{self.slug}"

    @property
    def export(self) -> str:
        return f"export:{self.slug}"

    @property
    def eval(self) -> str:
        return f"eval:{self.slug}"

    def robust(self, kind: str) -> str:
        return f"robust:{self.slug}:{kind}"

    @property
    def pose_recovery(self) -> str:
        return f"pose_recovery:{self.slug}"

    def in_order(self, plan: StudyPlan) -> list[str]:
        """This combination's stages in the order ``_run_stages`` works through them."""
        keys = [self.train, self.export, self.eval] + [self.robust(kind) for kind in plan.perturbations]
        return keys + ([self.pose_recovery] if plan.pose_recovery else [])


def stage_keys(plan: StudyPlan) -> list[str]:
    """Every stage of ``plan`` in the order a full run works through them."""
    return ["collect"] + [key for sensors in plan.combinations for key in ComboStages.of(sensors).in_order(plan)]
