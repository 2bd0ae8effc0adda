"""Success rates with their sampling uncertainty: the Wilson score interval.

A success rate of a few dozen trials moves by ten points between two runs of the same
policy, so every rate the application shows travels with its trial count ``n`` and a 95 %
interval. Wilson's interval is used instead of the normal approximation because it stays
inside [0, 1] and is still meaningful at 0 or n successes.
"""

from __future__ import annotations

import math
from typing import Sequence

Z_95 = 1.959963984540054
"""Two-sided 95 % quantile of the standard normal distribution."""


def wilson_interval(successes: float, n: int, z: float = Z_95) -> tuple[float, float] | None:
    """Wilson score interval ``(low, high)`` (fractions 0..1) of ``successes`` out of ``n``
    trials; None when ``n`` is 0. ``z``: the normal quantile (1.96 for 95 %)."""
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"successes must be within 0..n, got {successes} of {n}")
    if n == 0:
        return None
    p = successes / n
    z2 = z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def rate_with_interval(successes: float, n: int) -> dict:
    """``{"rate", "successes", "n", "ci95"}`` of one success count (rate and interval None at n = 0)."""
    ci = wilson_interval(successes, n)
    return {
        "rate": successes / n if n else None,
        "successes": successes,
        "n": int(n),
        "ci95": None if ci is None else [round(ci[0], 4), round(ci[1], 4)],
    }


def seed_spread(rates: Sequence[float | None]) -> dict:
    """Mean, sample standard deviation, min and max of per-seed success rates (None entries,
    seeds without trials, are left out); ``sd`` is None below two seeds."""
    vals = [float(r) for r in rates if r is not None]
    if not vals:
        return {"mean": None, "sd": None, "min": None, "max": None, "seeds": 0}
    mean = sum(vals) / len(vals)
    sd = math.sqrt(sum((v - mean) ** 2 for v in vals) / (len(vals) - 1)) if len(vals) > 1 else None
    return {
        "mean": round(mean, 4),
        "sd": None if sd is None else round(sd, 4),
        "min": min(vals),
        "max": max(vals),
        "seeds": len(vals),
    }


def interval_text(successes: float, n: int) -> str:
    """``"62% [57–67%], n=360"``: a rate as the pages and explanations print it."""
    ci = wilson_interval(successes, n)
    if ci is None:
        return "no trials"
    return f"{successes / n:.0%} [{100 * ci[0]:.0f}–{100 * ci[1]:.0f}%], n={n}"
