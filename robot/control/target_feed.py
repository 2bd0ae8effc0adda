"""Which target the impedance controller tracks this tick — one owner for simulator and hardware.

A target arrives either directly (:meth:`TargetFeed.command`: an operator move, a hold) or
as a chunk of 1 kHz points in the trajectory buffer (:meth:`TargetFeed.push`: a policy's
interpolated chunk; the latest chunk wins). While the buffer holds points they override the
direct target. Every new target passes the safety guard (workspace box, step limits) once;
it is filtered again on later ticks only while a clamp is still walking it in.
"""

from __future__ import annotations

import numpy as np

from tactilab.robot.control.safety import SafetyGuard
from tactilab.robot.control.trajectory_buffer import TrajectoryBuffer


class TargetFeed:
    """Direct target + trajectory buffer → the safety-filtered active target (poses (7,))."""

    def __init__(self, guard: SafetyGuard, trajectory: TrajectoryBuffer):
        self.guard = guard
        self.trajectory = trajectory
        self.commanded = np.zeros(7)
        self.active = np.zeros(7)
        """The target tracked now, after safety filtering (not a copy)."""
        self._filtered_from: np.ndarray | None = None
        """The commanded target the active one was last filtered from (identity check)."""
        self.following_trajectory = False

    def reset(self, pose: np.ndarray) -> None:
        """Track ``pose`` (7,) from now on; pending trajectory points are dropped."""
        self.commanded = np.array(pose, dtype=float).copy()
        self.active = self.commanded.copy()
        self._filtered_from = None
        self.trajectory.clear()
        self.following_trajectory = False

    def command(self, pose: np.ndarray) -> None:
        """A direct target (7,); it replaces what the trajectory buffer still held."""
        if self.following_trajectory:
            self.trajectory.clear()
            self.following_trajectory = False
        self.commanded = pose
        self._filtered_from = None

    def push(self, points: np.ndarray, replace: bool = True) -> None:
        """Queue 1 kHz points (N, 7); ``replace`` drops the pending ones (the latest chunk wins)."""
        self.trajectory.push_chunk(points, replace=replace)
        self.following_trajectory = True

    def next(self) -> np.ndarray:
        """Advance one control tick and return the active target (not a copy)."""
        if self.following_trajectory:
            point = self.trajectory.next_target()
            if point is not None and point is not self.commanded:
                self.commanded = point
                self._filtered_from = None
        if self.commanded is not self._filtered_from:
            counters = self.guard.counters
            before = sum(counters.values())
            self.active = self.guard.filter_target(self.commanded, self.active)
            clamped = sum(counters.values()) != before
            self._filtered_from = None if clamped else self.commanded
        return self.active
