"""Evetac on real hardware: a DVXplorer (Mini) event camera read through dv-processing.

The camera (640 x 480) is binned by 4 to the simulator's 160 x 120 frame format, and events
are accumulated over fixed windows (10 ms) into frames by :func:`accumulate_window`, the same
definition the simulated Evetac's frames satisfy. Each window end publishes, like the
simulator, the window's raw events on ``"evetac_events"`` and then its frame on ``"evetac"``.

Time: the camera's (or recording's) microsecond clock is mapped onto the cell clock once,
at the first event: ``t_cell_s = clock_at_first_event + (ts_us - first_ts_us) * 1e-6``. Windows
are ``[first_ts_us + k W, first_ts_us + (k + 1) W)`` and a frame is stamped with its window's
end. A live camera's stamps therefore carry the first batch's transfer latency (~1 ms) as a
constant offset and drift with the camera's oscillator (ppm); a recording keeps its own
relative times, shifted to the cell clock at the moment it starts playing.
"""

from __future__ import annotations

import datetime
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from tactilab.robot.drivers.errors import DeviceUnavailable, import_driver_module
from tactilab.robot.drivers.streaming import StreamingSensor
from tactilab.robot.evetac_frames import EVENT_DTYPE, accumulate_window

DEVICE = "Evetac"
_LIVE_FLUSH_WINDOWS = 2
"""A live camera with no events (a quiet, filtered sensor) still closes a window once the cell
clock is this many windows past its end, so the stream keeps its rate."""


@dataclass(frozen=True)
class EvetacConfig:
    """Where the Evetac's events come from and how they become frames."""

    camera_name: str | None = None
    """Substring of the camera name (``"<model>_<serial>"``, e.g. the serial) to pick among the
    discovered cameras; None takes the first one."""
    source: str | None = None
    """An ``.aedat4`` recording to play instead of a camera."""
    window_ms: float = 10.0
    """Accumulation window (ms): thesis §2, 10 ms; the frame rate is 1000 / window_ms."""
    sensor_width_px: int = 640
    sensor_height_px: int = 480
    """Native resolution the source must report (DVXplorer / DVXplorer Mini)."""
    width_px: int = 160
    height_px: int = 120
    """Frame (and published event) resolution: the sensor binned by an integer factor."""
    noise_filter: bool = False
    """Drop background-activity events (dv.noise.BackgroundActivityNoiseFilter), at sensor resolution."""
    noise_filter_duration_ms: float = 2.0
    """An event survives if a neighbouring pixel fired within this time before it (ms; dv's default)."""
    realtime: bool = False
    """Pace a recording at its own speed; False plays it as fast as it reads."""

    def __post_init__(self) -> None:
        if self.window_ms <= 0 or round(self.window_ms * 1e3) < 1:
            raise ValueError(f"window_ms must be at least 1 µs, got {self.window_ms}")
        if self.sensor_width_px % self.width_px or self.sensor_height_px % self.height_px:
            raise ValueError(
                f"the sensor ({self.sensor_width_px} x {self.sensor_height_px} px) must bin by an "
                f"integer factor to the frame ({self.width_px} x {self.height_px} px)"
            )


def _dv():
    return import_driver_module("dv_processing", DEVICE, "dv-processing", "evetac")


def _dv_reason(exc: BaseException) -> str:
    """The readable part of a dv-processing error: its C++ messages open with a source location
    and end with a stack trace."""
    lines = [line.strip() for line in str(exc).split("Stacktrace:")[0].splitlines() if line.strip()]
    if len(lines) > 1 and ".hpp(" in lines[0]:
        lines = lines[1:]
    return " ".join(lines) or type(exc).__name__


def _camera_name(descriptor) -> str:
    return f"{descriptor.cameraModel}_{descriptor.serialNumber}"


def discover_evetac() -> list[str]:
    """Names (``"<model>_<serial>"``) of the connected dv cameras; DeviceUnavailable without dv-processing."""
    return [_camera_name(d) for d in _dv().io.camera.discover()]


def _pick_camera(dv, camera_name: str | None):
    """The descriptor to open, or DeviceUnavailable saying why there is none."""
    found = list(dv.io.camera.discover())
    if not found:
        raise DeviceUnavailable(
            DEVICE, "no DVXplorer camera found", "check the USB cable and the udev rules (dv.io.camera.discover() lists none)"
        )
    if camera_name is None:
        return found[0]
    matching = [d for d in found if camera_name in _camera_name(d)]
    if not matching:
        names = ", ".join(_camera_name(d) for d in found)
        raise DeviceUnavailable(
            DEVICE, f"no camera matching {camera_name!r} (found {names})", "set camera_name to part of one of these names"
        )
    return matching[0]


def _open_recording(dv, config: EvetacConfig):
    """A MonoCameraRecording of ``config.source`` with an event stream, or DeviceUnavailable."""
    path = Path(config.source).expanduser()
    if not path.is_file():
        raise DeviceUnavailable(DEVICE, f"recording {str(path)!r} not found", "check the Evetac source path")
    try:
        reader = dv.io.MonoCameraRecording(str(path))
    except Exception as exc:  # noqa: BLE001 — dv raises RuntimeError with a C++ trace for any bad file
        raise DeviceUnavailable(
            DEVICE, f"cannot read {path.name} ({_dv_reason(exc)})", "pass an .aedat4 recording written by DV or dv-processing"
        ) from None
    if not reader.isEventStreamAvailable():
        raise DeviceUnavailable(DEVICE, f"{path.name} has no event stream", "record the camera's events")
    return reader


def _check_resolution(reader, config: EvetacConfig, what: str) -> tuple[int, int]:
    resolution = reader.getEventResolution()
    expected = (config.sensor_width_px, config.sensor_height_px)
    if resolution is not None and tuple(resolution) != expected:
        raise DeviceUnavailable(
            DEVICE,
            f"{what} is {resolution[0]} x {resolution[1]} px, the configuration expects {expected[0]} x {expected[1]}",
            "set sensor_width_px / sensor_height_px (and the frame size) to match",
        )
    return expected


def evetac_status(config: EvetacConfig | None = None) -> tuple[bool, str]:
    """(usable, one-line reason) for ``tactilab doctor``; never opens a camera (it may be in use)."""
    config = config or EvetacConfig()
    try:
        dv = _dv()
        if config.source is not None:
            reader = _open_recording(dv, config)
            _check_resolution(reader, config, Path(config.source).name)
            return True, f"{DEVICE}: recording {Path(config.source).name} ({reader.getCameraName()})"
        return True, f"{DEVICE}: camera {_camera_name(_pick_camera(dv, config.camera_name))}"
    except DeviceUnavailable as exc:
        return False, str(exc)


class Evetac(StreamingSensor):
    """The Evetac as a :class:`StreamingSensor` named ``"evetac"``: uint8 frames (height_px x width_px).

    ``"evetac_events"`` carries each window's events as :data:`EVENT_DTYPE` in *binned* frame
    coordinates (x // factor, y // factor), the simulator's format, with t in cell seconds.
    A recording ends with its last, possibly partial, window.
    """

    def __init__(self, config: EvetacConfig | None = None, clock: Callable[[], float] = time.monotonic):
        self.config = config = config or EvetacConfig()
        super().__init__("evetac", 1000.0 / config.window_ms, (config.height_px, config.width_px), np.uint8, clock)
        self._window_us = round(config.window_ms * 1e3)
        self._bin_x = config.sensor_width_px // config.width_px
        self._bin_y = config.sensor_height_px // config.height_px
        self._reader = None
        self._filter = None
        self._reset_stream()

    def _reset_stream(self) -> None:
        self._first_us: int | None = None
        self._clock0_s = 0.0
        self._wall0_s = 0.0
        self._window = 0
        """Index of the window being filled, counted from the first event."""
        self._seen_window = 0
        """Window of the newest raw (unfiltered) event."""
        self._pending = np.empty(0, EVENT_DTYPE)
        self._pending_window = np.empty(0, np.int64)

    # --- StreamingSensor --------------------------------------------------------------
    def _open(self) -> None:
        dv = _dv()
        cfg = self.config
        if cfg.source is not None:
            reader = _open_recording(dv, cfg)
            what = Path(cfg.source).name
        else:
            descriptor = _pick_camera(dv, cfg.camera_name)
            try:
                reader = dv.io.camera.open(descriptor)
            except Exception as exc:  # noqa: BLE001 — unplugged between discover and open, busy, no permission
                raise DeviceUnavailable(
                    DEVICE,
                    f"cannot open {_camera_name(descriptor)} ({_dv_reason(exc)})",
                    "close other programs using the camera and check the udev rules",
                ) from None
            what = _camera_name(descriptor)
        resolution = _check_resolution(reader, cfg, what)
        self._filter = (
            dv.noise.BackgroundActivityNoiseFilter(
                resolution, datetime.timedelta(microseconds=round(cfg.noise_filter_duration_ms * 1e3))
            )
            if cfg.noise_filter
            else None
        )
        self._reader = reader
        self._reset_stream()

    def _close(self) -> None:
        # dv releases the USB device / file when the object goes.
        self._reader = None
        self._filter = None

    def _read(self) -> bool:
        reader = self._reader
        if reader is None:
            return False
        batch = reader.getNextEventBatch()
        if batch is None and self.config.source is not None:
            self._flush_partial()
            return False
        if batch is None or batch.size() == 0:
            if batch is None and not reader.isRunning():
                raise DeviceUnavailable(DEVICE, "the camera stopped streaming", "check the USB cable")
            self._close_quiet_windows()
            if batch is None:
                time.sleep(0.001)  # dv's camera read does not block
            return True
        if self._first_us is None:
            self._first_us = int(batch.getLowestTime())
            self._clock0_s = self.clock()
            self._wall0_s = time.monotonic()
        # Clock, windows and window closing follow the raw stream, so the filter cannot shift them.
        self._seen_window = max(self._seen_window, (int(batch.getHighestTime()) - self._first_us) // self._window_us)
        if self._filter is not None:
            self._filter.accept(batch)
            batch = self._filter.generateEvents()
        if batch.size():
            self._add(batch.numpy())
        self._close_windows_before(self._seen_window)
        return True

    # --- windows ----------------------------------------------------------------------
    def _add(self, raw: np.ndarray) -> None:
        """Queue a dv batch (fields timestamp µs, x, y, polarity 0/1) as binned events with their window index."""
        rel_us = raw["timestamp"].astype(np.int64) - self._first_us
        events = np.empty(len(raw), EVENT_DTYPE)
        events["t"] = self._clock0_s + rel_us * 1e-6
        events["x"] = raw["x"] // self._bin_x
        events["y"] = raw["y"] // self._bin_y
        events["p"] = np.where(raw["polarity"] > 0, 1, -1)
        # A late event (before an already closed window) joins the open one rather than rewrite the past.
        window = np.maximum(rel_us // self._window_us, self._window)
        self._pending = np.concatenate((self._pending, events))
        self._pending_window = np.concatenate((self._pending_window, window))

    def _close_windows_before(self, window: int) -> None:
        while self._window < window and not self._stop.is_set():
            self._close_window()

    def _close_window(self) -> None:
        n = int(np.searchsorted(self._pending_window, self._window, side="right"))
        events = self._pending[:n].copy()
        self._pending, self._pending_window = self._pending[n:], self._pending_window[n:]
        end_s = (self._window + 1) * self._window_us * 1e-6
        if self.config.realtime and self.config.source is not None:
            self._stop.wait(max(self._wall0_s + end_s - time.monotonic(), 0.0))
        t_end = self._clock0_s + end_s
        frame = accumulate_window(events, self.config.height_px, self.config.width_px)
        self._publish_extra("evetac_events", t_end, events)
        self._deliver(t_end, frame)
        self._window += 1

    def _close_quiet_windows(self) -> None:
        """Live camera without new events: close the windows the cell clock has left well behind."""
        if self._first_us is None or self.config.source is not None:
            return
        elapsed_windows = int((self.clock() - self._clock0_s) * 1e6 // self._window_us)
        self._close_windows_before(elapsed_windows - _LIVE_FLUSH_WINDOWS)

    def _flush_partial(self) -> None:
        """End of a recording: deliver the last window, which holds the last event, as it is."""
        if self._first_us is not None:
            self._close_windows_before(self._seen_window)
            if not self._stop.is_set() and self._window == self._seen_window:
                self._close_window()
