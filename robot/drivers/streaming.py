"""Sensors whose frames arrive on a capture thread: the common part of the camera drivers.

A driver implements :meth:`StreamingSensor._open`, :meth:`StreamingSensor._read` and
:meth:`StreamingSensor._close`; this class runs the thread, stamps frames with the
cell clock at capture, keeps the newest one for :meth:`latest` and hands every
frame to the cell's sink (which publishes it to recorders and live views).
"""

from __future__ import annotations

import abc
import threading
import time
from typing import Callable

import numpy as np

from tactilab.robot.drivers.errors import first_line
from tactilab.robot.interfaces import Sensor, SensorFrame

Sink = Callable[[str, float, object], None]
"""``sink(stream_name, t_s, payload)``, the work cell's publish function."""


class StreamingSensor(Sensor):
    """A :class:`Sensor` fed by a background capture thread.

    ``clock``: the cell clock in seconds (host monotonic time by default); every frame
    is stamped with it right after the read returns.
    """

    def __init__(
        self,
        name: str,
        rate_hz: float,
        frame_shape: tuple[int, ...],
        frame_dtype=np.uint8,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.name = name
        self.rate_hz = float(rate_hz)
        self.frame_shape = tuple(frame_shape)
        self.frame_dtype = np.dtype(frame_dtype)
        self.clock = clock
        self.frames = 0
        self.error: str | None = None
        """Why the capture thread ended early (one line), None while healthy."""
        self.exhausted = False
        """True once a file source has no more frames."""
        self._latest: SensorFrame | None = None
        self._sink: Sink | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    # --- what drivers implement -------------------------------------------------------
    @abc.abstractmethod
    def _open(self) -> None:
        """Connect to the device (or file); raise DeviceUnavailable with a one-line reason."""

    @abc.abstractmethod
    def _read(self) -> bool:
        """Block for the next frame(s) and deliver them with :meth:`_deliver`; False at the end of a file source."""

    @abc.abstractmethod
    def _close(self) -> None:
        """Release the device."""

    # --- lifecycle ---------------------------------------------------------------------
    def set_sink(self, sink: Sink | None) -> None:
        """Where every new frame goes besides :meth:`latest` (the cell's publish)."""
        self._sink = sink

    def start(self) -> None:
        """Open the device and start capturing; DeviceUnavailable when it cannot be opened."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name=f"{self.name}-capture", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop capturing and release the device."""
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)
        self._thread = None
        self._close()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def wait_frames(self, count: int, timeout_s: float = 5.0) -> bool:
        """Block until ``count`` frames have arrived (True) or the timeout / end of source (False)."""
        deadline = time.monotonic() + timeout_s
        while self.frames < count:
            if time.monotonic() > deadline or (not self.running and self._thread is not None) or self.exhausted:
                return self.frames >= count
            time.sleep(0.002)
        return True

    # --- Sensor interface -------------------------------------------------------------
    def latest(self) -> SensorFrame | None:
        return self._latest

    # --- for drivers ------------------------------------------------------------------
    def _deliver(self, t_s: float, data: np.ndarray) -> SensorFrame:
        """Store ``data`` as the newest frame stamped ``t_s`` and publish it."""
        with self._lock:
            frame = SensorFrame(t_s=t_s, index=self.frames, data=data)
            self._latest = frame
            self.frames += 1
        sink = self._sink
        if sink is not None:
            sink(self.name, t_s, frame)
        return frame

    def _publish_extra(self, stream: str, t_s: float, payload: object) -> None:
        """Publish a side stream (Evetac's raw events) through the same sink."""
        sink = self._sink
        if sink is not None:
            sink(stream, t_s, payload)

    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                if not self._read():
                    self.exhausted = True
                    break
        except Exception as exc:  # noqa: BLE001 — the operator sees one line; the thread must not die silently
            self.error = f"{self.name}: capture stopped ({first_line(exc)})"
