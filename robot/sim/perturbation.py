"""Perturbations of the thesis' robustness test (§5.4.2), scheduled at a time or in a phase."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field


class PerturbationKind(str, enum.Enum):
    FORCE = "force"
    """External force on the end effector (N), along ``direction`` (default EE y)."""
    VISUAL = "visual"
    """RealSense view blacked out; magnitude unused."""
    TACTILE = "tactile"
    """Push on the match tip (N) across the stick, in the pad plane."""


class Phase(str, enum.Enum):
    APPROACH = "approach"
    """From the trial start until the first contact of the tip with the plate."""


@dataclass(frozen=True)
class Perturbation:
    """One perturbation: ``kind`` for ``duration_s`` with ``magnitude``.

    Start either at the absolute cell time ``at_s`` or ``after_s`` into
    ``phase``; a phase perturbation whose phase ends before it starts is
    skipped (and reported as such), as in the thesis where perturbations are
    applied only before the first contact.
    """

    kind: PerturbationKind
    duration_s: float
    magnitude: float = 0.0
    at_s: float | None = None
    phase: Phase | None = None
    after_s: float = 0.0
    direction: tuple[float, float, float] | None = None
    """World direction of a force perturbation; None means the EE y axis at its start."""
    until_contact: bool = False
    """End early at the tip's first contact with the plate (a push that belongs to the approach only)."""

    def __post_init__(self):
        if (self.at_s is None) == (self.phase is None):
            raise ValueError("a perturbation starts either at_s or in a phase, not both/neither")
        if self.duration_s <= 0:
            raise ValueError("duration_s must be > 0")
        if self.magnitude < 0:
            raise ValueError("magnitude must be >= 0 (use direction for the sign)")


@dataclass
class AppliedPerturbation:
    """What the cell actually did with a scheduled perturbation."""

    perturbation: Perturbation
    start_t_s: float | None = None
    end_t_s: float | None = None
    skipped: bool = False
    direction: tuple[float, float, float] | None = None

    def as_dict(self) -> dict:
        p = self.perturbation
        return {
            "kind": p.kind.value,
            "magnitude": p.magnitude,
            "duration_s": p.duration_s,
            "start_t_s": self.start_t_s,
            "end_t_s": self.end_t_s,
            "skipped": self.skipped,
            "direction": self.direction,
        }


@dataclass
class PerturbationSchedule:
    """Tracks which perturbations are active at each tick."""

    items: list[AppliedPerturbation] = field(default_factory=list)

    @classmethod
    def of(cls, perturbations) -> "PerturbationSchedule":
        return cls([AppliedPerturbation(p) for p in perturbations])

    def add(self, perturbation: Perturbation) -> None:
        self.items.append(AppliedPerturbation(perturbation))

    def update(self, t_s: float, in_approach: bool, phase_start_t_s: float = 0.0) -> list[AppliedPerturbation]:
        """Start/stop perturbations at time ``t_s``; returns the active ones."""
        active = []
        for item in self.items:
            p = item.perturbation
            if item.skipped or (item.end_t_s is not None and t_s >= item.end_t_s):
                continue
            if p.until_contact and not in_approach:
                if item.start_t_s is None:
                    item.skipped = True
                else:
                    item.end_t_s = t_s
                continue
            if item.start_t_s is None:
                if p.at_s is not None:
                    due = t_s >= p.at_s
                else:
                    if not in_approach:
                        item.skipped = True
                        continue
                    due = t_s >= phase_start_t_s + p.after_s
                if not due:
                    continue
                item.start_t_s = t_s
                item.end_t_s = t_s + p.duration_s
            active.append(item)
        return active

    def log(self) -> list[dict]:
        return [item.as_dict() for item in self.items]
