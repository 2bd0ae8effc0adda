"""Align every stream of an episode to one rate f_ds by time stamp (thesis eq. 4.3).

Streams are recorded at their own rates (proprio 600 Hz, Evetac 100 Hz,
RealSense 30 Hz, GelSight 18 Hz) with their own time stamps (s, cell clock).
The sampler lays a regular grid of ticks at ``f_ds_hz`` over the episode and,
for each stream, picks the **latest sample at or before each tick**
(``np.searchsorted``). Ticks before every selected stream has produced a
sample are dropped, and so are ticks after the earliest last sample (a stream
that ended would otherwise be held stale).

The result is per-stream index arrays into the episode, so that image frames
are read only at the ticks actually used.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from tactilab.policy.episodes.format import default_stream_specs

NOMINAL_RATES_HZ: dict[str, float] = {
    name: spec.rate_hz for name, spec in default_stream_specs().items() if spec.rate_hz > 0
}
"""Recording rates of thesis Table 4.1 (Hz): proprio 600, evetac 100, realsense 30, gelsight 18."""

DEFAULT_F_DS_HZ = 10.0
"""Default downsampling rate (Hz); must stay below the slowest used sensor (GelSight, 18 Hz)."""

TICK_TOLERANCE_S = 1e-6
"""A sample stamped up to 1 µs after a tick still counts as "at" the tick (float rounding of the grid)."""


@dataclass(frozen=True)
class Alignment:
    """Result of :func:`align_streams` for one episode.

    ``tick_times_s``: (L,) float64 tick times (s). ``indices[stream]``: (L,) int64
    index of the sample of ``stream`` used at each tick (latest at or before it).
    """

    f_ds_hz: float
    tick_times_s: np.ndarray
    indices: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.tick_times_s.shape[0])


def check_f_ds(f_ds_hz: float, streams: Sequence[str], rates_hz: Mapping[str, float] | None = None) -> None:
    """Raise ``ValueError`` unless ``0 < f_ds_hz <`` the slowest nominal rate of ``streams`` (Hz).

    ``rates_hz`` overrides :data:`NOMINAL_RATES_HZ`; streams with no known rate are skipped
    here (their measured rate is still checked by :func:`align_streams`).
    """
    f = float(f_ds_hz)
    if not np.isfinite(f) or f <= 0.0:
        raise ValueError(f"f_ds_hz must be a positive number of Hz, got {f_ds_hz!r}")
    rates = dict(NOMINAL_RATES_HZ)
    rates.update(rates_hz or {})
    known = {s: float(rates[s]) for s in streams if s in rates and rates[s] > 0}
    if not known:
        return
    slowest = min(known, key=known.get)
    if f >= known[slowest]:
        raise ValueError(
            f"f_ds_hz={f:g} Hz must be below the slowest used stream's rate "
            f"({slowest}: {known[slowest]:g} Hz)"
        )


def _measured_rate_hz(ts: np.ndarray) -> float | None:
    """1 / median sample interval (Hz), or None with fewer than two samples."""
    if ts.shape[0] < 2:
        return None
    dt = float(np.median(np.diff(ts)))
    return None if dt <= 0 else 1.0 / dt


def align_streams(
    timestamps: Mapping[str, np.ndarray],
    f_ds_hz: float = DEFAULT_F_DS_HZ,
    rates_hz: Mapping[str, float] | None = None,
    t_anchor_s: float | None = None,
    tolerance_s: float = TICK_TOLERANCE_S,
    *,
    repeat_slower_streams: bool = False,
) -> Alignment:
    """Downsample streams to ``f_ds_hz`` by time stamp.

    Parameters
    ----------
    timestamps:
        stream name → (N,) increasing time stamps (s).
    f_ds_hz:
        target rate (Hz), below every stream's nominal and measured rate.
    rates_hz:
        nominal rates overriding :data:`NOMINAL_RATES_HZ`.
    t_anchor_s:
        time (s) of tick 0 of the grid; default: the first ``proprio`` sample when that
        stream is present (so all sensor combinations share one grid), else the earliest
        first sample. Ticks are ``t_anchor_s + k / f_ds_hz``.
    tolerance_s:
        slack for float rounding of tick times (s).
    repeat_slower_streams:
        allow ``f_ds_hz`` above a stream's rate: that stream's latest sample is then repeated
        on several ticks (exports at a camera's rate do that; training never does).
    """
    if not timestamps:
        raise ValueError("timestamps: no streams to align")
    if repeat_slower_streams:
        if not (np.isfinite(float(f_ds_hz)) and float(f_ds_hz) > 0):
            raise ValueError(f"f_ds_hz must be a positive number of Hz, got {f_ds_hz!r}")
    else:
        check_f_ds(f_ds_hz, list(timestamps), rates_hz)
    ts = {}
    for name, t in timestamps.items():
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        if t.shape[0] == 0:
            raise ValueError(f"timestamps: stream {name!r} has no samples")
        if np.any(np.diff(t) < 0):
            raise ValueError(f"timestamps: stream {name!r} is not sorted in time")
        measured = _measured_rate_hz(t)
        if not repeat_slower_streams and measured is not None and f_ds_hz >= measured * (1.0 - 1e-3):
            raise ValueError(
                f"f_ds_hz={f_ds_hz:g} Hz must be below the slowest used stream's rate "
                f"({name}: measured {measured:.3g} Hz)"
            )
        ts[name] = t

    if t_anchor_s is None:
        t_anchor_s = float(ts["proprio"][0]) if "proprio" in ts else min(float(t[0]) for t in ts.values())
    t_all_started = max(float(t[0]) for t in ts.values())
    t_end = min(float(t[-1]) for t in ts.values())
    period = 1.0 / float(f_ds_hz)
    k_first = max(0, int(np.ceil((t_all_started - tolerance_s - t_anchor_s) / period)))
    k_last = int(np.floor((t_end + tolerance_s - t_anchor_s) / period))
    ticks = t_anchor_s + np.arange(k_first, max(k_first, k_last + 1), dtype=np.float64) * period
    # guard the float rounding of the ceil/floor above
    ticks = ticks[(ticks >= t_all_started - tolerance_s) & (ticks <= t_end + tolerance_s)]

    indices = {}
    for name, t in ts.items():
        idx = np.searchsorted(t, ticks + tolerance_s, side="right") - 1
        indices[name] = idx.astype(np.int64)
    return Alignment(float(f_ds_hz), ticks, indices)


def align_episode(
    source,
    streams: Sequence[str],
    f_ds_hz: float = DEFAULT_F_DS_HZ,
    rates_hz: Mapping[str, float] | None = None,
    *,
    repeat_slower_streams: bool = False,
) -> Alignment:
    """:func:`align_streams` on ``source.timestamps(s)`` of the given streams of an ``EpisodeSource``.

    Only the named streams are touched.
    """
    return align_streams({s: source.timestamps(s) for s in streams}, f_ds_hz, rates_hz,
                         repeat_slower_streams=repeat_slower_streams)
