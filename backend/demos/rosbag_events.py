"""Evetac events from a bag → the recorded Evetac frames and raw events, window by window.

The same frames the live driver makes: fixed windows anchored at the episode's time 0, each
closed once an event at or after its end has arrived (empty windows give the all-grey frame),
the sensor binned by a whole factor, the frame time the window's end.
"""

from __future__ import annotations

import numpy as np

from tactilab.robot.evetac_frames import EVENT_DTYPE, accumulate_window


class EventBinner:
    """Accumulate absolute-time events into windows of ``window_s`` starting at ``t0_s``.

    ``sensor_size`` / ``frame_size``: (width, height) px of the camera and of the frames.
    :meth:`add` and :meth:`finish` yield ``(t_end_s, frame, events)`` per closed window, with
    times relative to ``t0_s`` and binned coordinates; events before ``t0_s`` are dropped.
    """

    def __init__(self, window_s: float, sensor_size: tuple[int, int], frame_size: tuple[int, int], t0_s: float):
        self.window_s, self.t0_s = float(window_s), float(t0_s)
        self.width_px, self.height_px = frame_size
        self.bin_x, self.bin_y = sensor_size[0] // frame_size[0], sensor_size[1] // frame_size[1]
        self.window = 0
        self.pending = np.empty(0, EVENT_DTYPE)

    def add(self, events: np.ndarray):
        """Take a batch of events (absolute ``t`` s, sensor x / y, p ±1); yield the windows it closes."""
        binned = events[events["t"] >= self.t0_s].copy()
        binned["t"] -= self.t0_s
        binned["x"] //= self.bin_x
        binned["y"] //= self.bin_y
        self.pending = np.concatenate((self.pending, binned))
        while len(self.pending) and self.pending["t"][-1] >= self._end(self.window):
            yield self._close()

    def finish(self):
        """Yield the last, partly filled window (if it holds events)."""
        if len(self.pending):
            yield self._close()

    def _end(self, window: int) -> float:
        return (window + 1) * self.window_s

    def _close(self) -> tuple[float, np.ndarray, np.ndarray]:
        end = self._end(self.window)
        n = int(np.searchsorted(self.pending["t"], end, side="left"))
        events, self.pending = self.pending[:n], self.pending[n:]
        self.window += 1
        return end, accumulate_window(events, self.height_px, self.width_px), events
