"""Why a strike was weak: the strokes of trials (or demos) summarised against the ignition window.

The simulator records, per trial, how the match head met the striker strip
(:func:`tactilab.robot.sim.outcome.stroke_summary`): the slide, the peak normal force, and
the share of the strip contact spent below the force window (``light``), above it
(``heavy``) or inside it but too slow (``slow``). A weak strike slid on the strip without
reaching the match's ignition work, so one of three things was missing:

- **light**: most of the contact pressed below the window's minimum force (polishing);
- **slow**: the force was right but the head slid too slowly for too long;
- **short**: neither dominates — the stroke in the window was simply too short.

:func:`stroke_profile` gives the medians of a set of strokes and, for the weak strikes among
them, how many fall under each cause; comparing a policy's profile with its demonstrations'
shows what it does differently from the demonstrator.
"""

from __future__ import annotations

import statistics
from typing import Iterable, Mapping

STROKE_FIELDS = (
    "strip_slide_mm",
    "window_slide_mm",
    "max_normal_force_n",
    "strip_contact_s",
    "light_share",
    "slow_share",
    "heavy_share",
    "heat_fraction",
    "touchdown_mm",
    "liftoff_mm",
)
CAUSE_SHARE = 0.5
"""A cause is named when more than this share of the strip contact fell under it."""
WEAK_CAUSES = ("light", "slow", "short")


def weak_strike_cause(stroke: Mapping) -> str:
    """``"light"``, ``"slow"`` or ``"short"`` for one weak strike's stroke (see the module docstring)."""
    light, slow = stroke.get("light_share") or 0.0, stroke.get("slow_share") or 0.0
    if light > CAUSE_SHARE and light >= slow:
        return "light"
    if slow > CAUSE_SHARE:
        return "slow"
    return "short"


def stroke_profile(records: Iterable[tuple[str | None, Mapping | None]]) -> dict:
    """Profile of ``(outcome, stroke)`` pairs (strokes None are skipped: recorded before strokes were).

    Returns ``n`` (strokes read), ``median`` (each of :data:`STROKE_FIELDS` over the strokes
    that touched the strip), ``median_lit`` / ``median_weak`` (the same over lit strokes and
    weak strikes), ``weak_strikes`` and ``weak_causes`` (count per cause).
    """
    strokes = [(outcome, s) for outcome, s in records if s]
    on_strip = [s for _, s in strokes if (s.get("strip_contact_s") or 0.0) > 0.0]
    weak = [s for o, s in strokes if o == "weak_strike"]
    causes = {c: 0 for c in WEAK_CAUSES}
    for s in weak:
        causes[weak_strike_cause(s)] += 1
    return {
        "n": len(strokes),
        "median": _medians(on_strip),
        "median_lit": _medians([s for o, s in strokes if o == "lit"]),
        "median_weak": _medians(weak),
        "weak_strikes": len(weak),
        "weak_causes": causes,
    }


def _medians(strokes: list[Mapping]) -> dict | None:
    if not strokes:
        return None
    out = {}
    for key in STROKE_FIELDS:
        values = [float(s[key]) for s in strokes if s.get(key) is not None]
        out[key] = round(statistics.median(values), 3) if values else None
    return out
