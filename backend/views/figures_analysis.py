"""Plotly figures of encoder analyses and training (thesis Fig. 6.4, Fig. 6.5, training logs)
from plain Python data; JSON-ready dicts with ``"data"`` and ``"layout"`` like
:mod:`tactilab.backend.views.figures` (whose colours they share)."""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from tactilab.backend.views.figures import OTHER_COLOR, SENSOR_COLORS, SENSOR_LABELS, _to_dict, combination_label

EVENT_STYLES = {
    "first_contact": ("initial contact", "#2CA02C"),
    "ignition": ("match lit", "#D62728"),
    "end": ("finished", "#1F77B4"),
}
"""Fig. 6.4's event markers: initial contact green, match-lit red, task finished blue."""
RESPONSIVENESS_ORDER = ("evetac", "gelsight", "realsense")
"""Row order of Fig. 6.4 (Evetac first)."""


def _event_time(events: Mapping, name: str) -> float | None:
    # Accept TrialResult.as_dict() keys ("ignition_t_s") as well as the short names.
    v = events.get(name, events.get(f"{name}_t_s"))
    if v is None:
        return None
    v = float(v)
    return None if math.isnan(v) else v


def _clean(values) -> list:
    """Floats with non-finite entries as None (JSON has no NaN; plotly draws a gap)."""
    arr = np.asarray(values, dtype=float).reshape(-1)
    return [float(v) if math.isfinite(v) else None for v in arr]


# --- (e) Fig. 6.4: temporal responsiveness ------------------------------------------------
EVENT_LABEL_STEP_PX = 16
"""Vertical distance of the stacked event labels above the first row (px): one line of text."""


def _add_event_markers(fig, events: Mapping) -> list[tuple[str, float]]:
    """Dotted lines through every row at each event, labelled above the plot one label per line
    (in time order, so that close events do not print over each other); returns (name, time) drawn."""
    marked = sorted(
        ((name, when) for name in EVENT_STYLES if (when := _event_time(events, name)) is not None), key=lambda e: e[1]
    )
    for k, (name, when) in enumerate(marked):
        label, color = EVENT_STYLES[name]
        # One shape in paper y spans every row: the rows share (match) the first x axis.
        fig.add_shape(
            type="line", xref="x", yref="paper", x0=when, x1=when, y0=0, y1=1, line={"color": color, "dash": "dot", "width": 1.5}
        )
        # Above the subplot titles: 22 px clears the first row's title, then one line per label.
        fig.add_annotation(
            x=when,
            xref="x",
            y=1.0,
            yref="paper",
            yanchor="bottom",
            yshift=22 + EVENT_LABEL_STEP_PX * k,
            text=f"{label} {when:.2f} s",
            showarrow=False,
            font={"color": color, "size": 11},
            name=f"event-{name}",
        )
        # An invisible trace gives the event a legend entry.
        fig.add_trace(
            go.Scatter(x=[None], y=[None], mode="lines", name=f"{label} ({when:.2f} s)", line={"color": color, "dash": "dot"}),
            row=1,
            col=1,
        )
    return marked


def responsiveness_figure(
    t_s, lambdas: Mapping[str, Sequence[float]], events: Mapping | None = None, title: str | None = None
) -> dict:
    """λ per modality vs time (Fig. 6.4): one row per sensor (Evetac, GelSight, RealSense
    first, as in the thesis), shared time axis.

    ``t_s``: (N,) times (s); ``lambdas``: sensor → (N,) λ (latent units, from
    :func:`tactilab.policy.analysis.responsiveness_by_modality`); ``events``: times (s) of
    ``first_contact``, ``ignition``, ``end`` (also read as ``*_t_s``, the keys of
    ``TrialResult.as_dict()``; None / missing: not drawn) — dotted vertical lines through
    all rows, coloured as in the thesis.
    """
    t = _clean(t_s)
    for s, lam in lambdas.items():
        if len(np.asarray(lam).reshape(-1)) != len(t):
            raise ValueError(f"lambdas[{s!r}]: {len(np.asarray(lam).reshape(-1))} values for {len(t)} times")
    order = [s for s in RESPONSIVENESS_ORDER if s in lambdas] + [s for s in lambdas if s not in RESPONSIVENESS_ORDER]
    rows = max(len(order), 1)
    fig = make_subplots(
        rows=rows,
        cols=1,
        shared_xaxes=True,
        vertical_spacing=0.06,
        subplot_titles=[SENSOR_LABELS.get(s, s) for s in order] or None,
    )
    for i, s in enumerate(order, start=1):
        label = SENSOR_LABELS.get(s, s)
        fig.add_trace(
            go.Scatter(
                x=t,
                y=_clean(lambdas[s]),
                mode="lines",
                name=label,
                line={"color": SENSOR_COLORS.get(s, OTHER_COLOR), "width": 1.6},
                hovertemplate=label + " t=%{x:.2f} s λ=%{y:.3g}<extra></extra>",
            ),
            row=i,
            col=1,
        )
        fig.update_yaxes(title_text="λ", rangemode="tozero", row=i, col=1)
    times = [v for v in t if v is not None]
    marked = _add_event_markers(fig, events or {})
    span = [min(times + [w for _, w in marked]), max(times + [w for _, w in marked])] if times or marked else [0.0, 1.0]
    pad = 0.02 * max(span[1] - span[0], 1e-3)
    # The axis covers the data and every marker: an event after the last inference (the end) stays visible.
    fig.update_xaxes(range=[span[0] - pad, span[1] + pad])
    fig.update_xaxes(title_text="time (s)", row=rows, col=1)
    fig.update_layout(
        title={"text": title or "Temporal responsiveness λ"},
        plot_bgcolor="white",
        height=max(300, 180 * rows + 140),
        margin={"t": 90 + 16 * len(marked)},
    )
    return _to_dict(fig)


# --- (f) Fig. 6.5: pose similarity -----------------------------------------------------------
def pose_similarity_heatmap(
    similarity, labels: Sequence[str], sensors=None, title: str | None = None, zmin: float = -1.0, zmax: float = 1.0
) -> dict:
    """Pairwise cosine similarity of the pose embeddings (Fig. 6.5): (P, P) matrix with pose
    labels like ``"S,-20"`` on both axes (first pose top-left), dark blue low, white high.
    ``sensors``: the combination (title only); ``zmin`` / ``zmax``: colour range (default
    the full cosine range)."""
    m = np.asarray(similarity, dtype=float)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise ValueError(f"similarity: expected a square (P, P) matrix, got shape {m.shape}")
    labels = [str(v) for v in labels]
    if len(labels) != m.shape[0]:
        raise ValueError(f"labels: {len(labels)} labels for a {m.shape[0]} × {m.shape[0]} matrix")
    z = [_clean(row) for row in m]
    fig = go.Figure(
        go.Heatmap(
            z=z,
            x=labels,
            y=labels,
            zmin=zmin,
            zmax=zmax,
            colorscale=[[0.0, "#08306B"], [0.5, "#6BAED6"], [1.0, "#FFFFFF"]],
            colorbar={"title": {"text": "cos sim."}},
            hovertemplate="%{y} vs %{x}: %{z:.3f}<extra></extra>",
        )
    )
    name = title or ("Pose similarity" + (f" — {combination_label(sensors)}" if sensors is not None else ""))
    fig.update_layout(
        title={"text": name},
        xaxis={"title": {"text": "match pose"}, "tickangle": -60},
        yaxis={"title": {"text": "match pose"}, "autorange": "reversed", "scaleanchor": "x"},
        plot_bgcolor="white",
    )
    return _to_dict(fig)


# --- (g) training curves ----------------------------------------------------------------------
def _series(metrics: Sequence[Mapping], key: str) -> tuple[list, list]:
    xs, ys = [], []
    for row in metrics:
        v, e = row.get(key), row.get("epoch")
        if v is None or e is None:
            continue
        v = float(v)
        if math.isfinite(v):
            xs.append(e)
            ys.append(v)
    return xs, ys


def training_curves(metrics: Sequence[Mapping], title: str | None = None, log_loss: bool = True) -> dict:
    """Training progress from the run log's per-epoch dicts (keys ``epoch``, ``train_loss``,
    ``test_loss``, ``test_action_err_mm``, ``test_action_err_deg``; missing / None values —
    test metrics are evaluated every few epochs only — are skipped).

    Top: train and test loss (noise-prediction MSE, log scale when ``log_loss``); bottom:
    test action position error (mm, left axis) and rotation error (deg, right axis) vs epoch.
    """
    fig = make_subplots(
        rows=2,
        cols=1,
        shared_xaxes=True,
        vertical_spacing=0.08,
        specs=[[{}], [{"secondary_y": True}]],
        subplot_titles=("loss", "test action error"),
    )
    for key, name, color, dash in (("train_loss", "train loss", "#4C72B0", None), ("test_loss", "test loss", "#C44E52", "dash")):
        x, y = _series(metrics, key)
        fig.add_trace(
            go.Scatter(
                x=x, y=y, name=name, mode="lines" if key == "train_loss" else "lines+markers", line={"color": color, "dash": dash}
            ),
            row=1,
            col=1,
        )
    x, y = _series(metrics, "test_action_err_mm")
    fig.add_trace(
        go.Scatter(x=x, y=y, name="position error (mm)", mode="lines+markers", line={"color": "#55A868"}),
        row=2,
        col=1,
        secondary_y=False,
    )
    x, y = _series(metrics, "test_action_err_deg")
    fig.add_trace(
        go.Scatter(x=x, y=y, name="rotation error (deg)", mode="lines+markers", line={"color": "#8172B3", "dash": "dot"}),
        row=2,
        col=1,
        secondary_y=True,
    )
    fig.update_yaxes(title_text="loss", type="log" if log_loss else "linear", row=1, col=1)
    fig.update_yaxes(title_text="mm", rangemode="tozero", row=2, col=1, secondary_y=False)
    fig.update_yaxes(title_text="deg", rangemode="tozero", row=2, col=1, secondary_y=True)
    fig.update_xaxes(title_text="epoch", row=2, col=1)
    fig.update_layout(
        title={"text": title or "Training"}, plot_bgcolor="white", height=600, legend={"orientation": "h", "y": -0.15}
    )
    return _to_dict(fig)
