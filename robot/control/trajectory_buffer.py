"""FIFO of 1 kHz target points between the inference thread and the control loop.

Thesis §4.4–4.5: inference pushes interpolated chunks without blocking the
controller; the controller publishes one point per tick. A point is a pose
``[x, y, z, qx, qy, qz, qw]`` (m, scalar-last quaternion).
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["TrajectoryBuffer", "TrajectoryBufferStats"]


@dataclass
class TrajectoryBufferStats:
    """Counters since construction (or :meth:`TrajectoryBuffer.clear`).

    pushed_chunks: calls of ``push_chunk`` with at least one point.
    published_points: points popped by ``next_target``.
    dropped_points: points discarded because the buffer was full (oldest
        first).
    replaced_points: pending points discarded by a replacing push (the newer
        chunk superseded them; expected, not a fault).
    underruns: ticks served from the held last point because nothing was
        pending.
    """

    pushed_chunks: int = 0
    published_points: int = 0
    dropped_points: int = 0
    replaced_points: int = 0
    underruns: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class TrajectoryBuffer:
    """Thread-safe FIFO of target points with hold-last on underrun.

    Args:
        max_points: capacity in points (ticks); e.g. 2000 = 2 s at 1 kHz.

    The stored points are read-only views: ``next_target`` hands them out
    without a copy (it runs every millisecond), and nobody can edit a point
    that the buffer still holds.
    """

    def __init__(self, max_points: int) -> None:
        if max_points < 1:
            raise ValueError("max_points must be >= 1")
        self.max_points = int(max_points)
        self._lock = threading.Lock()
        self._points: deque[np.ndarray] = deque()
        self._last: np.ndarray | None = None
        self._stats = TrajectoryBufferStats()

    def push_chunk(self, points: np.ndarray, replace: bool = True) -> None:
        """Queue a chunk of (N, 7) points, earliest first.

        replace=True: pending points are discarded and the new chunk is
        published next — "the latest chunk wins" (thesis Fig. 4.5).
        replace=False: the chunk is appended. Either way at most
        ``max_points`` stay queued; beyond that the oldest are dropped and
        counted in ``stats.dropped_points``.
        """
        chunk = np.array(points, dtype=float)  # private copy
        if chunk.ndim != 2 or chunk.shape[1] != 7:
            raise ValueError(f"points must be (N, 7), got {chunk.shape}")
        if len(chunk) == 0:
            return
        chunk.setflags(write=False)
        with self._lock:
            if replace:
                self._stats.replaced_points += len(self._points)
                self._points.clear()
            self._points.extend(chunk)
            overflow = len(self._points) - self.max_points
            for _ in range(overflow):
                self._points.popleft()
            self._stats.dropped_points += max(overflow, 0)
            self._stats.pushed_chunks += 1

    def next_target(self) -> np.ndarray | None:
        """Pop the target for this control tick, (7,) read-only.

        When nothing is pending the last published point is returned again
        (the robot holds its target, counted as an underrun); ``None`` before
        any point has been published.
        """
        with self._lock:
            if self._points:
                self._last = self._points.popleft()
                self._stats.published_points += 1
            elif self._last is not None:
                self._stats.underruns += 1
            return self._last

    @property
    def pending(self) -> int:
        """Number of points queued and not yet published."""
        with self._lock:
            return len(self._points)

    @property
    def last_published(self) -> np.ndarray | None:
        """The point most recently returned by ``next_target`` (or None)."""
        with self._lock:
            return self._last

    def clear(self) -> None:
        """Forget pending points, the held point and the counters."""
        with self._lock:
            self._points.clear()
            self._last = None
            self._stats = TrajectoryBufferStats()

    @property
    def stats(self) -> TrajectoryBufferStats:
        """A snapshot of the counters."""
        with self._lock:
            return TrajectoryBufferStats(**asdict(self._stats))
