"""What the live views show: robot state and the latest sensor frames as JPEG.

A :class:`LiveSource` is either a cell stepped in this process (:class:`CellSource`: a
recording, a dashboard trial, the idle cell) or the feed a campaign worker process sends
(:class:`FeedSource`). Streams ask for the latest frame and get ``(index, jpeg)``: the
newest frame wins, nothing queues up behind a slow client.
"""

from __future__ import annotations

import threading

import cv2
import numpy as np

from tactilab.robot.interfaces import RobotMode

SENSOR_NAMES = ("realsense", "gelsight", "evetac")
JPEG_QUALITY = 80


def encode_jpeg(image: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """uint8 (H, W) or (H, W, 3) RGB → JPEG bytes."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:  # pragma: no cover - cv2 fails only on invalid arrays
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def cell_state(cell) -> dict:
    """JSON-ready state of a simulated cell (SI units)."""
    robot = cell.robot
    match = cell.match
    t = cell.time_s()
    return {
        "t_s": t,
        "q_rad": [float(v) for v in cell.q],
        "ee_pose": [float(v) for v in robot.ee_pose()],
        "target_pose": [float(v) for v in robot.active_target],
        "wrench": [float(v) for v in robot.wrench_estimate],
        "tip_position_m": [float(v) for v in cell.tip_position],
        "mode": robot.mode.value,
        "in_contact": bool(match.last.in_contact),
        "lit": bool(match.flame_burning(t)),
        "broken": bool(match.broken),
        "stop_reason": robot.guard.stop_reason,
        "pose_label": {"coverage_mm": cell.pose_label.coverage_mm, "angle_deg": cell.pose_label.angle_deg},
    }


class LiveSource:
    """Interface of what the streams read."""

    def state(self) -> dict | None:
        raise NotImplementedError

    def frame(self, sensor: str) -> tuple[int, bytes] | None:
        """``(frame index, JPEG)`` of the newest frame of ``sensor``, None if none yet."""
        raise NotImplementedError

    def estop(self, reason: str) -> None:
        raise NotImplementedError

    def reset(self) -> None:
        raise NotImplementedError


class CellSource(LiveSource):
    """A cell stepped by another thread of this process; frames encoded on demand, once each."""

    def __init__(self, cell):
        self.cell = cell
        self._lock = threading.Lock()
        self._cache: dict[str, tuple[int, bytes]] = {}

    def state(self) -> dict:
        return cell_state(self.cell)

    def frame(self, sensor: str) -> tuple[int, bytes] | None:
        source = self.cell.sensors.get(sensor)
        latest = None if source is None else source.latest()
        if latest is None:
            return None
        with self._lock:
            cached = self._cache.get(sensor)
            if cached is not None and cached[0] == latest.index:
                return cached
        encoded = (latest.index, encode_jpeg(latest.data))
        with self._lock:
            self._cache[sensor] = encoded
        return encoded

    def estop(self, reason: str) -> None:
        self.cell.robot.estop(reason)

    def reset(self) -> None:
        self.cell.robot.set_mode(RobotMode.IMPEDANCE)


class FeedSource(LiveSource):
    """Latest state + frames pushed by a worker process (:meth:`update`); e-stop via a shared flag.

    ``estop_flag``: a ``multiprocessing`` shared value the worker reads every control tick.
    """

    def __init__(self, estop_flag=None):
        self._lock = threading.Lock()
        self._state: dict | None = None
        self._frames: dict[str, tuple[int, bytes]] = {}
        self.estop_flag = estop_flag

    def update(self, state: dict | None, frames: dict[str, tuple[int, bytes]]) -> None:
        with self._lock:
            if state is not None:
                self._state = state
            self._frames.update(frames)

    def state(self) -> dict | None:
        with self._lock:
            return self._state

    def frame(self, sensor: str) -> tuple[int, bytes] | None:
        with self._lock:
            return self._frames.get(sensor)

    def estop(self, reason: str) -> None:
        if self.estop_flag is not None:
            self.estop_flag.value = 1

    def reset(self) -> None:
        if self.estop_flag is not None:
            self.estop_flag.value = 0
