"""Trial outcome classification from what the match physics recorded."""

from __future__ import annotations

import enum
from dataclasses import dataclass

from tactilab.robot.sim.match_physics import MatchEvents


class Outcome(str, enum.Enum):
    """How a trial ended. Only ``LIT`` is a success."""

    LIT = "lit"
    BROKEN = "broken"
    MISSED_STRIP = "missed_strip"
    """Touched the plate but never slid on the striker strip."""
    NO_CONTACT = "no_contact"
    WEAK_STRIKE = "weak_strike"
    """Slid on the strip but not hard/fast/long enough to ignite."""
    TIMEOUT = "timeout"
    """Touched the plate but the stroke never finished within the time limit."""
    SAFETY_STOP = "safety_stop"


FAILURE_MODES = tuple(o for o in Outcome if o is not Outcome.LIT)


@dataclass(frozen=True)
class TrialResult:
    """Outcome and event times (s on the cell clock; None if it did not happen)."""

    outcome: Outcome
    first_contact_t_s: float | None
    ignition_t_s: float | None
    break_t_s: float | None
    end_t_s: float
    safety_reason: str | None = None
    stroke: dict | None = None
    """How the head met the strip (:func:`stroke_summary`); None where nothing measured it (hardware)."""

    @property
    def success(self) -> bool:
        return self.outcome is Outcome.LIT

    def as_dict(self) -> dict:
        return {
            "outcome": self.outcome.value,
            "success": self.success,
            "first_contact_t_s": self.first_contact_t_s,
            "ignition_t_s": self.ignition_t_s,
            "break_t_s": self.break_t_s,
            "end_t_s": self.end_t_s,
            "safety_reason": self.safety_reason,
            "stroke": self.stroke,
        }


def classify(events: MatchEvents, end_t_s: float, finished: bool, safety_reason: str | None = None) -> TrialResult:
    """Derive the outcome.

    ``finished`` is True when the stroke ended on its own (the arm retreated
    after contact, or the demonstration script completed); False when the
    trial hit its time limit. Precedence: a safety stop or a break ends the
    trial whatever else happened; ignition before either is a success.
    """
    if safety_reason is not None and events.ignition_t_s is None:
        outcome = Outcome.SAFETY_STOP
    elif events.ignition_t_s is not None:
        outcome = Outcome.LIT
    elif events.break_t_s is not None:
        outcome = Outcome.BROKEN
    elif events.first_contact_t_s is None:
        outcome = Outcome.NO_CONTACT
    elif not finished:
        outcome = Outcome.TIMEOUT
    elif events.first_strip_contact_t_s is None or events.strip_slide_m < 0.005:
        outcome = Outcome.MISSED_STRIP
    else:
        outcome = Outcome.WEAK_STRIKE
    return TrialResult(
        stroke=stroke_summary(events),
        outcome=outcome,
        first_contact_t_s=events.first_contact_t_s,
        ignition_t_s=events.ignition_t_s,
        break_t_s=events.break_t_s,
        end_t_s=end_t_s,
        safety_reason=safety_reason,
    )


def stroke_summary(events: MatchEvents) -> dict:
    """The stroke in the units a researcher reads it: strip slide (mm), peak normal force (N),
    strip-contact time (s) and the share of it below the force window (``light``), above it
    (``heavy``) or in it but too slow (``slow``), and the heat reached (fraction of the match's
    ignition work). A weak strike with a large ``light`` share pressed too softly; a large
    ``slow`` share slid too slowly; neither: the stroke was too short. ``touchdown_mm`` /
    ``liftoff_mm``: where the head first and last touched, up the strip from the plate centre
    (None without contact)."""
    contact = events.strip_contact_s

    def mm(metres: float | None) -> float | None:
        return None if metres is None else round(1e3 * metres, 2)

    def share(seconds: float) -> float | None:
        return round(seconds / contact, 3) if contact > 0 else None

    return {
        "strip_slide_mm": round(1e3 * events.strip_slide_m, 2),
        "window_slide_mm": round(1e3 * events.window_slide_m, 2),
        "max_normal_force_n": round(events.max_normal_force_n, 3),
        "strip_contact_s": round(contact, 3),
        "light_share": share(events.strip_light_s),
        "heavy_share": share(events.strip_heavy_s),
        "slow_share": share(events.strip_slow_s),
        "heat_fraction": round(events.heat_fraction, 3),
        "touchdown_mm": mm(events.touchdown_m),
        "liftoff_mm": mm(events.liftoff_m),
    }
