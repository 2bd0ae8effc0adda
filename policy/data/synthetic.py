"""In-memory episodes: an ``EpisodeSource`` over numpy arrays, and a synthetic demo builder.

Used by the loader benchmark (:mod:`.loader_bench`) and the tests; real episodes come from the
episode store, which implements the same protocol
(:class:`tactilab.policy.episodes.format.EpisodeSource`).
"""

from __future__ import annotations

from collections import Counter
from typing import Mapping

import numpy as np

from tactilab.policy.episodes.format import default_stream_specs


class ArrayEpisode:
    """``EpisodeSource`` over ``{stream: {"t": (N,) s, field: (N, ...) array}}``.

    Counts every access in ``reads[(stream, field)]`` (``field`` = ``"t"`` for
    :meth:`timestamps`) and the number of samples read in ``samples_read``, so tests can
    check that a pipeline touches only what it uses.
    """

    def __init__(self, data: Mapping[str, Mapping[str, np.ndarray]], attrs: dict | None = None):
        self._data = {s: dict(f) for s, f in data.items()}
        for s, f in self._data.items():
            if "t" not in f:
                raise ValueError(f"stream {s!r} has no 't' field")
        self._attrs = dict(attrs or {})
        self.reads: Counter = Counter()
        self.samples_read: Counter = Counter()

    def streams(self) -> list[str]:
        return list(self._data)

    def timestamps(self, stream: str) -> np.ndarray:
        self.reads[(stream, "t")] += 1
        return self._data[stream]["t"]

    def read(self, stream: str, field: str, indices=None) -> np.ndarray:
        self.reads[(stream, field)] += 1
        arr = self._data[stream][field]
        if indices is None:
            out = arr
        elif isinstance(indices, slice):
            out = arr[indices]
        else:
            idx = np.asarray(indices)
            if idx.size > 1 and np.any(np.diff(idx) < 0):
                raise ValueError("indices must be sorted")
            out = arr[idx]
        self.samples_read[(stream, field)] += int(out.shape[0])
        return out

    @property
    def attrs(self) -> dict:
        return self._attrs


def _pose_trajectory(t: np.ndarray, phase: float) -> np.ndarray:
    """Smooth EE poses (N, 7): position (m) along a stroke, unit quaternion [x, y, z, w]."""
    pos = np.stack(
        [0.45 + 0.05 * np.sin(0.8 * t + phase), 0.02 * t, 0.40 - 0.03 * np.cos(0.5 * t + phase)], axis=1
    )
    ang = 0.2 * np.sin(0.3 * t + phase)
    quat = np.stack([np.sin(ang / 2), np.zeros_like(t), np.zeros_like(t), np.cos(ang / 2)], axis=1)
    return np.concatenate([pos, quat], axis=1)


def synthetic_episode(
    duration_s: float = 8.0,
    seed: int = 0,
    start_s: Mapping[str, float] | None = None,
    rates_hz: Mapping[str, float] | None = None,
    pose_label: tuple[float, float] = (14.0, 0.0),
    sensors: tuple[str, ...] = ("gelsight", "evetac", "realsense"),
) -> ArrayEpisode:
    """A demo with every stream at the recording rates and shapes of the episode format.

    Images are structured uint8 (a gradient that drifts with the sample index, a bright
    blob, noise), so crops, colour changes and normalisation act on real content.
    ``start_s[stream]``: time of the first sample (s, default 0).
    """
    specs = default_stream_specs()
    rng = np.random.default_rng(seed)
    start = dict(start_s or {})
    rates = {s: specs[s].rate_hz for s in ("proprio", *sensors)}
    rates.update(rates_hz or {})
    data: dict[str, dict[str, np.ndarray]] = {}
    for name in ("proprio", *sensors):
        t0 = float(start.get(name, 0.0))
        n = int(np.floor((duration_s - t0) * rates[name])) + 1
        t = t0 + np.arange(n) / rates[name]
        if name == "proprio":
            ee = _pose_trajectory(t, phase=seed * 0.1)
            data[name] = {
                "t": t,
                "q": np.zeros((n, 7)),
                "dq": np.zeros((n, 7)),
                "ee_pose": ee,
                "wrench": np.zeros((n, 6)),
                "target_pose": ee + np.array([0.001, 0, -0.002, 0, 0, 0, 0]),
            }
            continue
        shape = specs[name].fields["frames"].shape
        H, W = shape[0], shape[1]
        k = np.arange(n, dtype=np.int32)[:, None, None]
        x = np.arange(W, dtype=np.int32)[None, None, :]
        y = np.arange(H, dtype=np.int32)[None, :, None]
        base = (((x + 2 * k) % W) * 120 // W + 60).astype(np.uint8)  # (n, 1, W) drifting gradient
        r2 = (H // 6) ** 2
        blob = ((y - H // 2) ** 2 + (x - (3 * k) % W) ** 2 < r2).astype(np.uint8) * np.uint8(40)
        noise = rng.integers(0, 30, size=(17, *shape), dtype=np.uint8)  # a pool, cycled
        img = base + blob  # (n, H, W)
        frames = noise[np.arange(n) % 17]
        frames += img[..., None] if len(shape) == 3 else img
        data[name] = {"t": t, "frames": frames}
    attrs = {
        "coverage_class_mm": float(pose_label[0]),  # the keys the episode store writes
        "angle_class_deg": float(pose_label[1]),
        "seed": int(seed),
        "rates_hz": rates,
    }
    return ArrayEpisode(data, attrs)
