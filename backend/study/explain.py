"""Why one sensor combination beats another in the simulator, from how their trials ended.

Each failure outcome of the task physics (SPEC §3) is lost for want of one kind of cue, and
the sensor models say which sensor carries that cue. So the outcome shares two combinations
differ in, read through that table, explain their order — and where it differs from the
thesis's real-robot order, the report says so with the same evidence.
"""

from __future__ import annotations

import math

from tactilab.backend.analysis.intervals import interval_text, wilson_interval
from tactilab.backend.training.policies import combo_label

OUTCOME_CUES = {
    "no_contact": (
        "reaching the plate and pressing on it",
        "where the tip is against the fixed plate: RealSense's view of both (roughly), GelSight's "
        "in-hand pose; and the touch itself: Evetac's onset strongly, GelSight faintly",
    ),
    "weak_strike": (
        "a stroke along the strip fast and firm enough to ignite",
        "sliding: Evetac's vibration events strongly, GelSight's marker shear faintly, RealSense not at all",
    ),
    "missed_strip": ("aiming the tip at the strip", "the in-hand pose: GelSight clearly, RealSense roughly, Evetac not at all"),
    "broken": (
        "pressing no harder than the match takes",
        "pressing load: GelSight's imprint depth, Evetac's dot motion at onset",
    ),
    "timeout": ("finishing the stroke in time", "progress along the task: RealSense's scene view"),
    "safety_stop": ("staying inside the safety limits", "contact load: GelSight and Evetac"),
}
"""Outcome → (what the trial failed at, which sensors carry the cue for it per SPEC §3)."""

Z_NOISE = 2.0
"""|z| below this for two success rates: within sampling noise (about 95 %)."""


def _z(wins_a: int, n_a: int, wins_b: int, n_b: int) -> float | None:
    """Two-proportion z statistic of a − b (pooled); None when it is undefined."""
    if not n_a or not n_b:
        return None
    pooled = (wins_a + wins_b) / (n_a + n_b)
    se = math.sqrt(pooled * (1.0 - pooled) * (1.0 / n_a + 1.0 / n_b))
    return (wins_a / n_a - wins_b / n_b) / se if se > 0 else None


def _label(key: str) -> str:
    return "{" + combo_label(key.split("+")).replace("+", ", ") + "}"


def compare(
    higher: str, lower: str, success: dict, trials: dict, outcomes: dict, thesis: dict, by_seed: dict | None = None
) -> dict:
    """One pair, ``higher`` measured at least as high as ``lower``: rates with their Wilson 95 %
    intervals and per-seed rates (``by_seed``: key → rate per training seed), thesis order, noise,
    outcome gaps. The gap counts as beyond noise only when the pooled z says so, the intervals do
    not overlap and, with several seeds, every seed of ``higher`` beats every seed of ``lower``."""
    n_hi, n_lo = trials[higher], trials[lower]
    wins_hi, wins_lo = outcomes[higher].get("lit", 0), outcomes[lower].get("lit", 0)
    z = _z(wins_hi, n_hi, wins_lo, n_lo)
    ci_hi, ci_lo = wilson_interval(wins_hi, n_hi), wilson_interval(wins_lo, n_lo)
    seeds_hi = [r for r in (by_seed or {}).get(higher, []) if r is not None]
    seeds_lo = [r for r in (by_seed or {}).get(lower, []) if r is not None]
    seeds_agree = None if len(seeds_hi) < 2 or len(seeds_lo) < 2 else min(seeds_hi) > max(seeds_lo)
    within = z is None or abs(z) < Z_NOISE or ci_hi[0] <= ci_lo[1] or seeds_agree is False
    gaps = []
    for outcome, (task, cue) in OUTCOME_CUES.items():
        share_hi, share_lo = outcomes[higher].get(outcome, 0) / n_hi, outcomes[lower].get(outcome, 0) / n_lo
        if share_hi != share_lo:
            gaps.append(
                {
                    "outcome": outcome,
                    "higher_share": round(share_hi, 4),
                    "lower_share": round(share_lo, 4),
                    "task": task,
                    "cue": cue,
                }
            )
    gaps.sort(key=lambda g: g["higher_share"] - g["lower_share"])  # what the higher one lost least first
    th_hi, th_lo = thesis.get(higher), thesis.get(lower)
    agrees = None if th_hi is None or th_lo is None else th_hi >= th_lo
    return {
        "higher": higher,
        "lower": lower,
        "success": [success[higher], success[lower]],
        "n": [n_hi, n_lo],
        "ci95": [[round(v, 4) for v in ci_hi], [round(v, 4) for v in ci_lo]],
        "by_seed": [seeds_hi, seeds_lo],
        "seeds_agree": seeds_agree,
        "thesis": [th_hi, th_lo],
        "agrees_with_thesis": agrees,
        "z": None if z is None else round(z, 2),
        "within_noise": within,
        "outcome_gaps": gaps,
        "text": _sentence(higher, lower, (wins_hi, n_hi, seeds_hi), (wins_lo, n_lo, seeds_lo), thesis, agrees, z, within, gaps),
    }


def _rate_text(wins: int, n: int, seeds: list[float]) -> str:
    text = interval_text(wins, n)
    if len(seeds) > 1:
        text += ", seeds " + " / ".join(f"{r:.0%}" for r in seeds)
    return text


def _sentence(higher, lower, hi, lo, thesis, agrees, z, within, gaps) -> str:
    a, b = _label(higher), _label(lower)
    text = f"{a} {_rate_text(*hi)} vs {b} {_rate_text(*lo)}"
    if agrees is not None:
        text += f" (thesis {thesis[higher]:.0%} vs {thesis[lower]:.0%}: {'same order' if agrees else 'order reversed'})"
    if within:
        text += (
            f"; the gap is within sampling noise (z = {0.0 if z is None else z:.1f}"
            + ("; the 95 % intervals overlap" if wilson_interval(*hi[:2])[0] <= wilson_interval(*lo[:2])[1] else "")
            + ("; the seeds overlap" if len(hi[2]) > 1 and len(lo[2]) > 1 and min(hi[2]) <= max(lo[2]) else "")
            + ")"
        )
    fewer = [g for g in gaps if g["lower_share"] - g["higher_share"] >= 0.02][:2]
    more = [g for g in gaps if g["higher_share"] - g["lower_share"] >= 0.02][-1:]
    for g in fewer:
        text += (
            f". {a} fails less at {g['task']} ({g['outcome'].replace('_', ' ')} {g['higher_share']:.0%} vs "
            f"{g['lower_share']:.0%} of trials), which needs {g['cue']}"
        )
    for g in more:
        text += (
            f". It fails more at {g['task']} ({g['outcome'].replace('_', ' ')} {g['higher_share']:.0%} vs "
            f"{g['lower_share']:.0%}), which needs {g['cue']}"
        )
    return text + "."


def explain_ranking(
    ranking: list[str], success: dict, trials: dict, outcomes: dict, thesis: dict, by_seed: dict | None = None
) -> list[dict]:
    """Each neighbour pair of the measured ``ranking`` and every pair the thesis orders the
    other way (the order reversals), explained by :func:`compare` (``by_seed``: per-seed rates)."""
    measured = [k for k in ranking if trials.get(k)]
    pairs = [(measured[i], measured[i + 1]) for i in range(len(measured) - 1)]
    for i, hi in enumerate(measured):
        for lo in measured[i + 2 :]:
            if hi in thesis and lo in thesis and thesis[hi] < thesis[lo]:
                pairs.append((hi, lo))
    return [compare(hi, lo, success, trials, outcomes, thesis, by_seed) for hi, lo in pairs]
