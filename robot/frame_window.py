"""A sensor seen through a window of its latest frames: what a policy observing at f_ds gets of the Evetac.

The Evetac delivers a frame every 10 ms; a policy observes every 100 ms. Its observation
is the merge of the frames since the previous one (:func:`~tactilab.robot.evetac_frames.merge_frames`),
the same merge the training data applies to the recorded frames, so that a contact onset between
two observations is not lost. Works on any :class:`~tactilab.robot.interfaces.WorkCell` (simulated
or real): the window subscribes to the cell's samples.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Mapping

import numpy as np

from tactilab.robot.evetac_frames import MAX_WINDOW_FRAMES, merge_frames
from tactilab.robot.interfaces import Sensor, SensorFrame, WorkCell


class FrameWindow(Sensor):
    """The latest ``window_frames`` frames of ``sensor`` merged into one (:meth:`latest`).

    Subscribes on construction; :meth:`close` unsubscribes. Until the window has seen a frame it
    answers the sensor's own latest frame (None before the first).
    """

    def __init__(self, cell: WorkCell, sensor: str, window_frames: int):
        if not 1 <= int(window_frames) <= MAX_WINDOW_FRAMES:
            raise ValueError(f"window_frames must be 1..{MAX_WINDOW_FRAMES}, got {window_frames!r}")
        base = cell.sensors[sensor]
        self.name, self.rate_hz = base.name, base.rate_hz
        self.frame_shape, self.frame_dtype = base.frame_shape, base.frame_dtype
        self._base = base
        self._frames: deque[SensorFrame] = deque(maxlen=int(window_frames))
        self._lock = threading.Lock()  # real drivers publish from their own threads
        self._unsubscribe = cell.subscribe(self._on_sample)

    def _on_sample(self, stream: str, _t_s: float, payload: object) -> None:
        if stream == self.name and isinstance(payload, SensorFrame):
            with self._lock:
                self._frames.append(payload)

    def latest(self) -> SensorFrame | None:
        with self._lock:
            frames = list(self._frames)
        if not frames:
            return self._base.latest()
        newest = frames[-1]
        if len(frames) == 1:
            return newest
        return SensorFrame(t_s=newest.t_s, index=newest.index, data=merge_frames(np.stack([f.data for f in frames])))

    def close(self) -> None:
        self._unsubscribe()


def observation_sources(cell: WorkCell, windows: Mapping[str, int]) -> dict[str, Sensor]:
    """The cell's sensors, those with a window of more than one frame replaced by a :class:`FrameWindow`.

    ``windows``: sensor → frames per observation (a policy's ``frame_windows``). Close the windows
    with :func:`close_sources` when the trial ends.
    """
    sources: dict[str, Sensor] = dict(cell.sensors)
    for sensor, frames in windows.items():
        if int(frames) > 1 and sensor in cell.sensors:
            sources[sensor] = FrameWindow(cell, sensor, int(frames))
    return sources


def close_sources(sources: Mapping[str, Sensor]) -> None:
    """Unsubscribe every :class:`FrameWindow` among ``sources``."""
    for source in sources.values():
        if isinstance(source, FrameWindow):
            source.close()
