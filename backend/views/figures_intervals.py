"""Interval and visibility helpers of the success bar charts in :mod:`.figures`.

A bar of 0 % has no height, so a combination that never succeeded looked like a missing
measurement; such bars are drawn a sliver tall (their label and hover still say 0 %). Every
measured bar with a known trial count carries its Wilson 95 % interval as an error bar.
"""

from __future__ import annotations

from typing import Mapping, Sequence

from tactilab.backend.analysis.intervals import wilson_interval

ZERO_BAR_HEIGHT = 0.012
"""Drawn height (fraction of the 0..1 axis) of a measured 0 % bar: visible, clearly not a success."""


def counts_of(value) -> tuple[float, int] | None:
    """(successes, n) of a measured value given as a mapping with ``successes`` + ``n`` or
    ``success_rate`` / ``rate`` + ``n``; None for a bare rate or no measurement."""
    if not isinstance(value, Mapping) or value.get("n") in (None, 0):
        return None
    n = int(value["n"])
    if value.get("successes") is not None:
        return float(value["successes"]), n
    rate = value.get("success_rate", value.get("rate"))
    return (float(rate) * n, n) if rate is not None else None


def visible_heights(rates: Sequence[float | None]) -> list[float | None]:
    """Bar heights to draw: a measured 0 is raised to :data:`ZERO_BAR_HEIGHT`, None stays a gap."""
    return [None if r is None else max(float(r), ZERO_BAR_HEIGHT) for r in rates]


def error_bars(rates: Sequence[float | None], counts: Sequence[tuple[float, int] | None]) -> dict:
    """Plotly ``error_y`` of the Wilson 95 % intervals around ``rates`` (no bar where a count is missing)."""
    plus, minus = [], []
    for rate, c in zip(rates, counts):
        ci = wilson_interval(*c) if c is not None and rate is not None else None
        plus.append(None if ci is None else max(ci[1] - rate, 0.0))
        minus.append(None if ci is None else max(rate - ci[0], 0.0))
    return {
        "type": "data",
        "symmetric": False,
        "array": plus,
        "arrayminus": minus,
        "visible": True,
        "color": "#333333",
        "thickness": 1.2,
        "width": 4,
    }


def interval_labels(counts: Sequence[tuple[float, int] | None]) -> list[str]:
    """Hover suffix per bar: `` 95 % CI 57–67 %, n=360`` (empty where the count is unknown)."""
    out = []
    for c in counts:
        ci = wilson_interval(*c) if c is not None else None
        out.append("" if ci is None else f"<br>95 % CI {ci[0]:.0%}–{ci[1]:.0%}, n={c[1]}")
    return out
