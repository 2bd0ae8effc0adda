"""Plotly figures of campaign results (thesis Fig. 6.1–6.3, Table 6.1) from plain Python data.

Every builder returns a JSON-ready dict with ``"data"`` and ``"layout"`` (the result of
``json.loads(fig.to_json())``: no numpy inside), ready for a REST response and
``Plotly.react`` in the browser. Nothing here touches the database: callers aggregate
trial rows into the small record / mapping shapes documented per builder.

Trial records (the input of :func:`success_grid` and the heatmap / marginal builders) are
dicts with ``coverage_mm`` and ``angle_deg`` (the labelled pose class) and either
``success`` (bool, one trial), or ``successes`` + ``n`` (counts), or ``success_rate``
(0..1) + ``n``; records of the same cell are pooled, so per-trial rows and per-cell
aggregates both work. Rates are fractions 0..1 throughout (axes show percent).

Colours are fixed per sensor (:data:`SENSOR_COLORS`) and per sensor combination
(:data:`COMBINATION_COLORS`); the λ, pose-similarity and training-curve figures are in
:mod:`tactilab.backend.views.figures_analysis`.
"""

from __future__ import annotations

import json
from typing import Iterable, Mapping, Sequence

import plotly.graph_objects as go
from plotly.subplots import make_subplots

from tactilab.backend.views.figures_intervals import counts_of, error_bars, interval_labels, visible_heights

SENSORS = ("realsense", "gelsight", "evetac")
SENSOR_LABELS = {"realsense": "RealSense", "gelsight": "GelSight", "evetac": "Evetac"}
SENSOR_COLORS = {"realsense": "#4C72B0", "gelsight": "#DD8452", "evetac": "#55A868"}

COMBINATIONS = (
    "realsense+gelsight+evetac",
    "realsense+gelsight",
    "realsense+evetac",
    "gelsight+evetac",
    "realsense",
)
"""The thesis' five sensor combinations (§5.4.1), in its order."""
COMBINATION_COLORS = {
    "realsense+gelsight+evetac": "#8172B3",
    "realsense+gelsight": "#C44E52",
    "realsense+evetac": "#937860",
    "gelsight+evetac": "#DA8BC3",
    "realsense": SENSOR_COLORS["realsense"],  # a single sensor keeps its sensor colour
}
OTHER_COLOR = "#8C8C8C"

COVERAGES_MM = (7.0, 14.0, 21.0)
COVERAGE_LABELS = {7.0: "Short", 14.0: "Middle", 21.0: "Long"}
ANGLES_DEG = (-20.0, -10.0, 0.0, 10.0, 20.0, 30.0)

THESIS_MEAN_SUCCESS = {
    "gelsight+evetac": 0.54,
    "realsense+gelsight+evetac": 0.53,
    "realsense+gelsight": 0.46,
    "realsense+evetac": 0.34,
    "realsense": 0.17,
}
"""Real-robot mean success over the 18 poses, 20 trials each (thesis Fig. 6.1)."""

PERTURBATIONS = ("force", "visual", "tactile")
PERTURBATION_LABELS = {"force": "Force perturb.", "visual": "Visual perturb.", "tactile": "Tactile perturb."}
THESIS_ROBUSTNESS = {
    "realsense+gelsight+evetac": {"force": "Robust", "visual": "Robust", "tactile": "Robust"},
    "realsense+gelsight": {"force": "Robust", "visual": "Robust", "tactile": "Robust"},
    "realsense+evetac": {"force": "Robust", "visual": "Robust", "tactile": "Not Robust"},
    "gelsight+evetac": {"force": "Robust", "visual": "N/A", "tactile": "Not Robust"},
    "realsense": {"force": "Robust", "visual": "Robust", "tactile": "N/A"},
}
"""Real-robot robustness verdicts (thesis Table 6.1)."""

ROBUST_THRESHOLD = 0.5
"""A numeric robustness result (success rate under the perturbation, 0..1) at or above
this reads "Robust". Assumption: the thesis gives verdicts only, no rates."""


# --- shared helpers -------------------------------------------------------------------
def combination_key(sensors) -> str:
    """Canonical key of a sensor combination: ``"gelsight+evetac"`` from a list / tuple of
    sensor names or a string joined by ``+`` or ``,`` (any order)."""
    names = sensors.replace(",", "+").split("+") if isinstance(sensors, str) else list(sensors)
    names = [n.strip() for n in names if n.strip()]
    unknown = sorted(set(names) - set(SENSORS))
    if unknown or not names:
        raise ValueError(f"sensors: expected a non-empty subset of {SENSORS}, got {sensors!r}")
    return "+".join(s for s in SENSORS if s in names)


def combination_label(sensors) -> str:
    """Thesis-style label, e.g. ``"{GelSight, Evetac}"``."""
    return "{" + ", ".join(SENSOR_LABELS[s] for s in combination_key(sensors).split("+")) + "}"


def combination_color(sensors) -> str:
    return COMBINATION_COLORS.get(combination_key(sensors), OTHER_COLOR)


def _ordered_combinations(keys: Iterable[str]) -> list[str]:
    keys = list(dict.fromkeys(keys))
    return [c for c in COMBINATIONS if c in keys] + [k for k in keys if k not in COMBINATIONS]


def _to_dict(fig: go.Figure) -> dict:
    return json.loads(fig.to_json())


def _class_index(value, classes: Sequence[float], field: str) -> int:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{field}: expected a number, got {value!r}") from None
    for i, c in enumerate(classes):
        if abs(v - c) < 1e-6:
            return i
    raise ValueError(f"{field}: {value!r} is not one of the thesis classes {classes}")


def _record_counts(rec: Mapping) -> tuple[float, int]:
    """(successes, trials) of one record (see the module docstring)."""
    if "success" in rec:
        return (1.0 if rec["success"] else 0.0), 1
    n = int(rec.get("n", 0))
    if n < 0:
        raise ValueError(f"n: must be >= 0, got {n}")
    if "successes" in rec:
        return float(rec["successes"]), n
    if "success_rate" in rec:
        return float(rec["success_rate"]) * n, n
    raise ValueError(f"record {dict(rec)!r}: needs 'success', 'successes' + 'n' or 'success_rate' + 'n'")


def success_grid(records: Iterable[Mapping]) -> dict:
    """Pool trial records into the 3 × 6 pose grid.

    Returns ``{"coverages_mm", "angles_deg", "rates", "successes", "n"}``: ``rates`` 3 × 6
    nested lists (rows coverage Short/Middle/Long, columns angle −20..30°), a fraction
    0..1 or None where a cell has no trials; ``successes`` and ``n`` the pooled counts.
    """
    succ = [[0.0] * len(ANGLES_DEG) for _ in COVERAGES_MM]
    n = [[0] * len(ANGLES_DEG) for _ in COVERAGES_MM]
    for rec in records:
        i = _class_index(rec.get("coverage_mm"), COVERAGES_MM, "coverage_mm")
        j = _class_index(rec.get("angle_deg"), ANGLES_DEG, "angle_deg")
        s, k = _record_counts(rec)
        succ[i][j] += s
        n[i][j] += k
    rates = [[(succ[i][j] / n[i][j]) if n[i][j] else None for j in range(len(ANGLES_DEG))] for i in range(len(COVERAGES_MM))]
    return {"coverages_mm": list(COVERAGES_MM), "angles_deg": list(ANGLES_DEG), "rates": rates, "successes": succ, "n": n}


def _mean(values) -> float | None:
    vals = [v for v in values if v is not None]
    return sum(vals) / len(vals) if vals else None


def marginals(records: Iterable[Mapping]) -> dict:
    """Per-angle (mean over coverages) and per-coverage (mean over angles) success of one
    combination: the mean of the cells' rates, each pose weighted equally as in the
    thesis' averages over poses; cells without trials are left out.

    Returns ``{"angles_deg", "by_angle", "n_by_angle", "coverages_mm", "by_coverage",
    "n_by_coverage", "mean", "n"}`` (rates 0..1 or None; ``mean``: over all cells).
    """
    g = success_grid(records)
    rates, n = g["rates"], g["n"]
    cols = range(len(ANGLES_DEG))
    rows = range(len(COVERAGES_MM))
    return {
        "angles_deg": list(ANGLES_DEG),
        "by_angle": [_mean(rates[i][j] for i in rows) for j in cols],
        "n_by_angle": [sum(n[i][j] for i in rows) for j in cols],
        "coverages_mm": list(COVERAGES_MM),
        "by_coverage": [_mean(rates[i][j] for j in cols) for i in rows],
        "n_by_coverage": [sum(n[i][j] for j in cols) for i in rows],
        "mean": _mean(r for row in rates for r in row),
        "n": sum(map(sum, n)),
    }


def _rate_n(value) -> tuple[float | None, int | None]:
    """A rate given as a number, a record dict, or None."""
    if value is None:
        return None, None
    if isinstance(value, Mapping):
        if "success_rate" in value and "successes" not in value:
            return float(value["success_rate"]), (int(value["n"]) if "n" in value else None)
        s, k = _record_counts(value)
        return (s / k if k else None), k
    return float(value), None


def _pct(rate: float | None) -> str:
    return "" if rate is None else f"{100.0 * rate:.0f}%"


# --- (a) Fig. 6.2: success heatmap of one combination -----------------------------------
def success_heatmap(records: Iterable[Mapping], sensors=None, title: str | None = None) -> dict:
    """3 coverages × 6 angles success-rate heatmap of one sensor combination (Fig. 6.2).

    ``records``: trial records (module docstring); ``sensors``: the combination (for the
    title only). z is the rate 0..1 (None: no trials, drawn as an empty grey cell); every
    cell shows its rate and trial count n, the hover repeats them with the pose.
    """
    g = success_grid(records)
    y = [COVERAGE_LABELS[c] for c in COVERAGES_MM]
    x = [f"{a:g}°" for a in ANGLES_DEG]
    text, hover = [], []
    for i, row in enumerate(g["rates"]):
        text.append([f"{_pct(r)}<br>n={g['n'][i][j]}" if r is not None else "" for j, r in enumerate(row)])
        hover.append(
            [
                f"{y[i]} ({COVERAGES_MM[i]:g} mm), {x[j]}<br>"
                + (f"success {_pct(r)} ({g['successes'][i][j]:g}/{g['n'][i][j]})" if r is not None else "no trials")
                for j, r in enumerate(row)
            ]
        )
    fig = go.Figure(
        go.Heatmap(
            z=g["rates"],
            x=x,
            y=y,
            zmin=0.0,
            zmax=1.0,
            colorscale="RdYlGn",
            text=text,
            texttemplate="%{text}",
            hovertext=hover,
            hoverinfo="text",
            colorbar={"title": {"text": "success"}, "tickformat": ".0%"},
            hoverongaps=True,
            xgap=2,
            ygap=2,
        )
    )
    name = title or ("Success rate per pose" + (f" — {combination_label(sensors)}" if sensors is not None else ""))
    fig.update_layout(
        title={"text": name},
        xaxis={"title": {"text": "match angle"}},
        yaxis={"title": {"text": "coverage"}, "autorange": "reversed"},
        plot_bgcolor="#E5E5E5",
        margin={"t": 60},
    )  # grey: cells without trials stand out
    return _to_dict(fig)


# --- (b) Fig. 6.1: mean success per combination vs the thesis --------------------------
def mean_success_bars(measured: Mapping, include_thesis: bool = True, title: str | None = None) -> dict:
    """Mean success per sensor combination (Fig. 6.1), with the thesis' real-robot values.

    ``measured``: combination (key, list or ``+``-string) → rate 0..1, or a dict with
    ``success_rate`` (+ ``n``) or ``successes`` + ``n``. Combinations are shown in thesis
    order, plus all thesis combinations when ``include_thesis`` (missing measurements are
    gaps). Two traces: "simulation" (solid, combination colours) and "thesis (real robot,
    Fig. 6.1)" (same colours, hatched).
    """
    values = {combination_key(k): _rate_n(v) for k, v in measured.items()}
    counts = {combination_key(k): counts_of(v) for k, v in measured.items()}
    keys = _ordered_combinations(list(values) + (list(THESIS_MEAN_SUCCESS) if include_thesis else []))
    x = [combination_label(k) for k in keys]
    colors = [combination_color(k) for k in keys]
    sim = [values.get(k, (None, None))[0] for k in keys]
    bar_counts = [counts.get(k) for k in keys]
    n = [values.get(k, (None, None))[1] for k in keys]
    fig = go.Figure(
        go.Bar(
            name="simulation",
            x=x,
            y=visible_heights(sim),
            marker={"color": colors},
            text=[_pct(v) for v in sim],
            textposition="outside",
            error_y=error_bars(sim, bar_counts),
            customdata=[
                [_pct(v), ("" if k is None else f" (n={k})") + ci] for v, k, ci in zip(sim, n, interval_labels(bar_counts))
            ],
            hovertemplate="%{x}<br>simulation %{customdata[0]}%{customdata[1]}<extra></extra>",
        )
    )
    if include_thesis:
        th = [THESIS_MEAN_SUCCESS.get(k) for k in keys]
        fig.add_trace(
            go.Bar(
                name="thesis (real robot, Fig. 6.1)",
                x=x,
                y=th,
                text=[_pct(v) for v in th],
                textposition="outside",
                marker={"color": colors, "opacity": 0.45, "pattern": {"shape": "/"}},
                hovertemplate="%{x}<br>thesis %{y:.0%}<extra></extra>",
            )
        )
    fig.update_layout(
        title={"text": title or "Mean success over all poses"},
        barmode="group",
        yaxis={"title": {"text": "success rate"}, "tickformat": ".0%", "range": [0, 1.05]},
        legend={"orientation": "h", "y": -0.2},
        plot_bgcolor="white",
    )
    return _to_dict(fig)


# --- (c) Fig. 6.3: marginals over angle and coverage -----------------------------------
def marginal_success_bars(per_combination: Mapping, title: str | None = None) -> dict:
    """Success per angle (top, mean over coverages) and per coverage (bottom, mean over
    angles) for every combination, grouped bars, with the mean over all combinations as a
    light-blue bar (Fig. 6.3). ``per_combination``: combination → trial records."""
    stats = {combination_key(k): marginals(v) for k, v in per_combination.items()}
    keys = _ordered_combinations(stats)
    fig = make_subplots(
        rows=2,
        cols=1,
        vertical_spacing=0.14,
        subplot_titles=("per angle (mean over coverages)", "per coverage (mean over angles)"),
    )
    ang_x = [f"{a:g}°" for a in ANGLES_DEG]
    cov_x = [COVERAGE_LABELS[c] for c in COVERAGES_MM]
    for k in keys:
        m, color, label = stats[k], combination_color(k), combination_label(k)
        for row, x, axis, show in ((1, ang_x, "angle", True), (2, cov_x, "coverage", False)):
            fig.add_trace(
                go.Bar(
                    name=label,
                    legendgroup=k,
                    showlegend=show,
                    x=x,
                    y=visible_heights(m[f"by_{axis}"]),
                    marker={"color": color},
                    customdata=list(zip(map(_pct, m[f"by_{axis}"]), m[f"n_by_{axis}"])),
                    hovertemplate=label + " %{x}: %{customdata[0]} (n=%{customdata[1]})<extra></extra>",
                ),
                row=row,
                col=1,
            )
    if keys:
        mean_ang = [_mean(stats[k]["by_angle"][j] for k in keys) for j in range(len(ANGLES_DEG))]
        mean_cov = [_mean(stats[k]["by_coverage"][i] for k in keys) for i in range(len(COVERAGES_MM))]
        for row, x, y, show in ((1, ang_x, mean_ang, True), (2, cov_x, mean_cov, False)):
            fig.add_trace(
                go.Bar(
                    name="mean of combinations",
                    legendgroup="mean",
                    showlegend=show,
                    x=x,
                    y=y,
                    marker={"color": "#A6CEE3"},
                    hovertemplate="mean %{x}: %{y:.0%}<extra></extra>",
                ),
                row=row,
                col=1,
            )
    fig.update_yaxes(tickformat=".0%", range=[0, 1.05], title_text="success rate")
    fig.update_layout(
        title={"text": title or "Success per angle and per coverage"}, barmode="group", plot_bgcolor="white", height=650
    )
    return _to_dict(fig)


# --- (d) Table 6.1: robustness per perturbation ------------------------------------------
def _verdict(value, combo: str, kind: str) -> tuple[str, str | None]:
    """(text, "robust" / "not" / None) of one robustness entry."""
    sensors = combo.split("+")
    if value is None:
        if (kind == "visual" and "realsense" not in sensors) or (kind == "tactile" and not {"gelsight", "evetac"} & set(sensors)):
            return "N/A", None  # the perturbed sensor is not observed (as in Table 6.1)
        return "—", None
    if isinstance(value, bool):
        return ("Robust" if value else "Not Robust"), ("robust" if value else "not")
    if isinstance(value, str):
        low = value.strip().lower()
        return value, ("robust" if low == "robust" else "not" if low.startswith("not") else None)
    rate, n = _rate_n(value)
    if rate is None:
        return "—", None
    robust = rate >= ROBUST_THRESHOLD
    return f"{'Robust' if robust else 'Not Robust'} ({_pct(rate)}{'' if n is None else f', n={n}'})", (
        "robust" if robust else "not"
    )


def robustness_table(results: Mapping, include_thesis: bool = True, title: str | None = None) -> dict:
    """Robustness per combination and perturbation type (Table 6.1) as a plotly table.

    ``results``: combination → {``"force"`` / ``"visual"`` / ``"tactile"``: success rate
    0..1 under that perturbation, or a counts dict, a bool, or a verdict string}; a rate
    ≥ :data:`ROBUST_THRESHOLD` reads "Robust". Missing entries show "N/A" where the
    combination does not observe the perturbed sensor, else "—". With ``include_thesis``
    each perturbation gets a second column with the thesis verdict. Robust cells are
    tinted green, not robust ones red.
    """
    res = {combination_key(k): dict(v) for k, v in results.items()}
    keys = _ordered_combinations(list(res) + (list(THESIS_ROBUSTNESS) if include_thesis else []))
    tint = {"robust": "#DFF2E1", "not": "#F8DEDE", None: "white"}
    header = ["Combination"]
    columns: list[list[str]] = [[combination_label(k) for k in keys]]
    fills: list[list[str]] = [["white"] * len(keys)]
    for kind in PERTURBATIONS:
        sim = [_verdict(res.get(k, {}).get(kind), k, kind) for k in keys]
        header.append(PERTURBATION_LABELS[kind] + (" — sim" if include_thesis else ""))
        columns.append([t for t, _ in sim])
        fills.append([tint[c] for _, c in sim])
        if include_thesis:
            th = [_verdict(THESIS_ROBUSTNESS.get(k, {}).get(kind), k, kind) for k in keys]
            header.append(PERTURBATION_LABELS[kind] + " — thesis")
            columns.append([t for t, _ in th])
            fills.append([tint[c] for _, c in th])
    fig = go.Figure(
        go.Table(
            header={"values": header, "fill": {"color": "#E8EEF7"}, "align": "left"},
            cells={"values": columns, "fill": {"color": fills}, "align": "left", "height": 26},
        )
    )
    fig.update_layout(
        title={"text": title or "Robustness against perturbations (approach phase)"}, margin={"t": 60, "l": 10, "r": 10}
    )
    return _to_dict(fig)


# --- why trials fail: outcome shares per combination --------------------------------------
OUTCOME_ORDER = ("lit", "weak_strike", "no_contact", "missed_strip", "broken", "timeout", "safety_stop")
OUTCOME_COLORS = {
    "lit": "#2CA02C",
    "weak_strike": "#FFBF00",
    "no_contact": "#9EADC8",
    "missed_strip": "#FF7F0E",
    "broken": "#D62728",
    "timeout": "#8C564B",
    "safety_stop": "#000000",
}


def outcome_bars(outcomes: Mapping[str, Mapping[str, int]], title: str | None = None) -> dict:
    """Share of each trial outcome per combination (stacked horizontal bars, thesis order).

    ``outcomes``: combination → {outcome name → trial count}; names outside
    :data:`OUTCOME_ORDER` are stacked after it. Bars show fractions, hovers the counts.
    """
    keys = _ordered_combinations([combination_key(k) for k in outcomes])
    counts = {combination_key(k): dict(v) for k, v in outcomes.items()}
    names = list(OUTCOME_ORDER) + sorted({o for v in counts.values() for o in v} - set(OUTCOME_ORDER))
    y = [combination_label(k) for k in keys]
    totals = [max(sum(counts[k].values()), 1) for k in keys]
    fig = go.Figure()
    for name in names:
        n = [counts[k].get(name, 0) for k in keys]
        if not any(n):
            continue
        label = name.replace("_", " ")
        fig.add_trace(
            go.Bar(
                name=label,
                orientation="h",
                y=y,
                x=[c / t for c, t in zip(n, totals)],
                customdata=n,
                marker={"color": OUTCOME_COLORS.get(name, OTHER_COLOR)},
                hovertemplate="%{y}<br>" + label + ": %{customdata} trials (%{x:.0%})<extra></extra>",
            )
        )
    fig.update_layout(
        title={"text": title or "How the evaluation trials ended"},
        barmode="stack",
        xaxis={"title": {"text": "share of trials"}, "tickformat": ".0%", "range": [0, 1]},
        yaxis={"autorange": "reversed"},
        legend={"orientation": "h", "y": -0.25},
        plot_bgcolor="white",
    )
    return _to_dict(fig)
