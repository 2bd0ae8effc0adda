"""GelSight Mini behind the :class:`~tactilab.robot.interfaces.Sensor` interface.

The GelSight Mini is a UVC camera, so OpenCV reads it like any webcam. The driver
finds it by the name the kernel gives it (``/sys/class/video4linux/video*/name``),
because ``/dev/videoN`` numbers change with plug order. Each raw frame goes
through the same steps as in the vendor SDK and our simulator's output format:

    BGR capture → crop ``border_crop_fraction`` off every side (the gel's frame
    and the vignetted LED corners) → RGB → area-resize to ``width_px`` x
    ``height_px`` (160 x 120, like :class:`~tactilab.robot.sim.sensors.gelsight.GelSightConfig`)

A recording (a video file or an image sequence) can stand in for the camera
through the same ``cv2.VideoCapture`` path: replays and tests use it.
"""

from __future__ import annotations

import os
import re
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from tactilab.robot.drivers.errors import DeviceUnavailable
from tactilab.robot.drivers.streaming import StreamingSensor

DEVICE = "GelSight Mini"
"""How errors and ``tactilab doctor`` name the device."""
SYSFS_VIDEO_ROOT = Path("/sys/class/video4linux")
DEV_ROOT = Path("/dev")

CaptureFactory = Callable[..., "cv2.VideoCapture"]
"""``factory(index_or_path, api_preference)`` → an opened or unopened capture; ``cv2.VideoCapture`` by default."""


@dataclass(frozen=True)
class GelSightMiniConfig:
    """Where to read the GelSight Mini from and how frames are shaped for recording."""

    device_name: str = "GelSight Mini"
    """Looked up case-insensitively as a substring of the kernel's video device names, so
    whatever the kernel appends (a unit serial, truncation to 31 characters) does not matter."""
    device_index: int | None = None
    """Open ``/dev/video<index>`` directly instead of searching by name (other OSes, or two Minis)."""
    source: str | None = None
    """A recording instead of the device: a video file or a printf image-sequence pattern
    such as ``"frames/%04d.png"`` (read with the same ``cv2.VideoCapture`` path)."""
    realtime: bool = False
    """File sources only: pace frames at ``rate_hz`` (a live-looking replay) instead of
    delivering them as fast as they decode (tests, batch conversion). A device is always
    real time."""
    capture_width_px: int | None = 320
    capture_height_px: int | None = 240
    """Mode requested from the camera; UVC picks its nearest mode, and the crop and resize
    below work for whatever size arrives. None keeps the camera's default mode."""
    border_crop_fraction: float = 1.0 / 7.0
    """Fraction of the raw height (width) cut off the top and bottom (left and right) each:
    floor(H * f) rows and floor(W * f) columns. 1/7 is what the vendor SDK crops from the
    Mini; it removes the gel's rim and the dark corners and keeps the aspect ratio."""
    height_px: int = 120
    width_px: int = 160
    """Recorded frame size (px), the simulator's GelSight resolution."""
    rate_hz: float = 18.0
    """Recording rate (Hz). The thesis records the GelSight Mini at 18 Hz; the camera runs at 25 fps."""
    throttle: bool = True
    """Device only: deliver at most ``rate_hz`` frames per second by dropping camera frames on
    a fixed time grid (so the mean rate is ``rate_hz``, intervals are whole camera periods).
    False: deliver every camera frame (25 fps) and ``rate_hz`` is only nominal. Frames always
    carry their own host capture time, so either way downstream code resamples by time."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.border_crop_fraction < 0.5:
            raise ValueError("border_crop_fraction must be in [0, 0.5)")
        if self.rate_hz <= 0 or self.width_px <= 0 or self.height_px <= 0:
            raise ValueError("rate_hz, width_px and height_px must be positive")


def discover_gelsight(sysfs_root: Path | str = SYSFS_VIDEO_ROOT, device_name: str = "GelSight Mini") -> list[tuple[int, str]]:
    """Video devices whose kernel name contains ``device_name`` (any case): ``[(index, name)]`` by index.

    A Mini shows up as two nodes (capture and metadata) with the same name; only the
    lowest opens as a camera. Empty where sysfs does not exist (macOS, Windows).
    """
    wanted = device_name.casefold()
    found = []
    for index, name in _video_devices(Path(sysfs_root)):
        if wanted in name.casefold():
            found.append((index, name))
    return found


def to_recording_frame(raw: np.ndarray, config: GelSightMiniConfig) -> np.ndarray:
    """One raw OpenCV frame (BGR, BGRA or grey) → the recorded RGB uint8 (height_px, width_px, 3)."""
    h, w = raw.shape[:2]
    rows, cols = int(h * config.border_crop_fraction), int(w * config.border_crop_fraction)
    cropped = raw[rows : h - rows, cols : w - cols]
    if cropped.size == 0:
        raise RuntimeError(f"raw frame {w}x{h} is too small to crop")
    # Resizing before the colour conversion gives the same pixels (both act per channel)
    # on a quarter of the data.
    small = cv2.resize(cropped, (config.width_px, config.height_px), interpolation=cv2.INTER_AREA)
    if small.ndim == 2 or small.shape[2] == 1:
        rgb = cv2.cvtColor(small, cv2.COLOR_GRAY2RGB)
    elif small.shape[2] == 4:
        rgb = cv2.cvtColor(small, cv2.COLOR_BGRA2RGB)
    else:
        rgb = cv2.cvtColor(small, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(rgb, dtype=np.uint8)


class FrameRateLimiter:
    """Passes at most ``rate_hz`` of a faster stream's time stamps, on a fixed grid.

    A stamp passes when it is no earlier than half a period before the next grid time,
    then the grid advances one period: at most one frame per slot, so the mean rate is
    ``rate_hz`` whatever the camera's rate, and capture jitter below half a period drops
    nothing when the camera runs at ``rate_hz`` itself. After a stall longer than a
    period the grid restarts instead of bursting.
    """

    def __init__(self, rate_hz: float):
        self.period_s = 1.0 / rate_hz
        self._due_s: float | None = None

    def admit(self, t_s: float) -> bool:
        """True when the frame stamped ``t_s`` should be delivered."""
        if self._due_s is not None and t_s < self._due_s - 0.5 * self.period_s:
            return False
        self._due_s = t_s + self.period_s if self._due_s is None else self._due_s + self.period_s
        if self._due_s <= t_s:
            self._due_s = t_s + self.period_s
        return True


def gelsight_status(
    config: GelSightMiniConfig = GelSightMiniConfig(),
    *,
    sysfs_root: Path | str = SYSFS_VIDEO_ROOT,
    dev_root: Path | str = DEV_ROOT,
    capture_factory: CaptureFactory | None = None,
) -> tuple[bool, str]:
    """Whether the configured GelSight Mini can be opened now, and one line saying why (for ``tactilab doctor``).

    Opens the device (or recording) and releases it at once; no frames are streamed.
    A camera that another program is streaming from may report as unusable.
    """
    try:
        capture, label = _open_capture(config, Path(sysfs_root), Path(dev_root), capture_factory or cv2.VideoCapture)
    except DeviceUnavailable as exc:
        return False, str(exc)
    capture.release()
    return True, f"{DEVICE}: {label} opens"


class GelSightMini(StreamingSensor):
    """The GelSight Mini's frames as stream ``"gelsight"``: RGB uint8 (120, 160, 3) at 18 Hz.

    Each frame is stamped with ``clock()`` right after ``VideoCapture.read`` returns.
    ``sysfs_root``, ``dev_root`` and ``capture_factory`` exist so tests can fake the device
    listing and the camera; the defaults are the real system.
    """

    def __init__(
        self,
        config: GelSightMiniConfig = GelSightMiniConfig(),
        clock: Callable[[], float] = time.monotonic,
        *,
        sysfs_root: Path | str = SYSFS_VIDEO_ROOT,
        dev_root: Path | str = DEV_ROOT,
        capture_factory: CaptureFactory | None = None,
    ):
        super().__init__("gelsight", config.rate_hz, (config.height_px, config.width_px, 3), np.uint8, clock)
        self.config = config
        self.sysfs_root = Path(sysfs_root)
        self.dev_root = Path(dev_root)
        self.capture_factory = capture_factory or cv2.VideoCapture
        self.source_label: str | None = None
        """What is being read, e.g. ``"/dev/video2 (GelSight Mini R0B ...)"``; None until started."""
        self._capture = None
        # The capture thread can still be inside read() when stop() gives up waiting for it;
        # whoever holds this lock owns the capture, so it is never released mid-read.
        self._capture_lock = threading.Lock()
        self._limiter: FrameRateLimiter | None = None
        self._replay_start_s = 0.0
        self._replayed = 0

    def _open(self) -> None:
        capture, label = _open_capture(self.config, self.sysfs_root, self.dev_root, self.capture_factory)
        with self._capture_lock:
            self._capture = capture
        self.source_label = label
        is_device = self.config.source is None
        self._limiter = FrameRateLimiter(self.config.rate_hz) if is_device and self.config.throttle else None
        self._replay_start_s = time.monotonic()
        self._replayed = 0

    def _read(self) -> bool:
        if self.config.source is not None and self.config.realtime:
            due_s = self._replay_start_s + self._replayed / self.config.rate_hz
            if self._stop.wait(max(0.0, due_s - time.monotonic())):
                return True  # stopping, not the end of the file
        with self._capture_lock:
            capture = self._capture
            if capture is None:
                return True
            ok, raw = capture.read()
            t_s = self.clock()
            if self._stop.is_set() and capture is not self._capture:
                capture.release()  # _close gave up on the lock and left the release to us
        if not ok or raw is None:
            if self.config.source is not None:
                return False
            raise RuntimeError(f"no frame from {self.source_label} (unplugged or claimed by another program?)")
        self._replayed += 1
        if self._limiter is not None and not self._limiter.admit(t_s):
            return True
        self._deliver(t_s, to_recording_frame(raw, self.config))
        return True

    def _close(self) -> None:
        if self._capture_lock.acquire(timeout=1.0):
            try:
                if self._capture is not None:
                    self._capture.release()
            finally:
                self._capture = None
                self._capture_lock.release()
        else:
            self._capture = None  # the reader still holds it and releases it after its read


# --- finding and opening the camera ------------------------------------------------------------


def _video_devices(sysfs_root: Path) -> list[tuple[int, str]]:
    """Every ``video<N>`` under ``sysfs_root`` with its name, by index."""
    if not sysfs_root.is_dir():
        return []
    devices = []
    for entry in sysfs_root.iterdir():
        match = re.fullmatch(r"video(\d+)", entry.name)
        if match is None:
            continue
        try:
            name = (entry / "name").read_text(errors="replace").strip()
        except OSError:
            continue
        devices.append((int(match.group(1)), name))
    return sorted(devices)


def _open_capture(config: GelSightMiniConfig, sysfs_root: Path, dev_root: Path, factory: CaptureFactory) -> tuple[object, str]:
    """An opened capture for the configured recording or device and a label for it; DeviceUnavailable otherwise."""
    if config.source is not None:
        return _open_recording(config.source, factory), config.source
    if config.device_index is not None:
        names = dict(_video_devices(sysfs_root))
        candidates = [(config.device_index, names.get(config.device_index, ""))]
    else:
        candidates = discover_gelsight(sysfs_root, config.device_name)
        if not candidates:
            if not sysfs_root.is_dir():
                raise DeviceUnavailable(
                    DEVICE,
                    f"cannot list video devices by name ({sysfs_root} does not exist)",
                    "set device_index in the GelSight config",
                )
            raise DeviceUnavailable(
                DEVICE,
                f"no video device named {config.device_name!r} found",
                "check the USB cable and that your user is in the 'video' group (ls /dev/video*)",
            )
    api = cv2.CAP_V4L2 if sys.platform.startswith("linux") else cv2.CAP_ANY
    denied = []
    for index, name in candidates:
        node = dev_root / f"video{index}"
        if node.exists() and not os.access(node, os.R_OK | os.W_OK):
            denied.append(str(node))
            continue
        capture = factory(index, api)
        if capture is not None and capture.isOpened():
            _configure_camera(capture, config)
            return capture, f"{node} ({name})" if name else str(node)
        if capture is not None:
            capture.release()
    if denied:
        raise DeviceUnavailable(
            DEVICE,
            f"no permission to open {', '.join(denied)}",
            "add your user to the 'video' group (sudo usermod -aG video $USER) and log in again",
        )
    nodes = ", ".join(str(dev_root / f"video{index}") for index, _ in candidates)
    raise DeviceUnavailable(
        DEVICE,
        f"{nodes} would not open as a camera",
        "close other programs using it (another tactilab, a video call) and replug the USB cable",
    )


def _configure_camera(capture, config: GelSightMiniConfig) -> None:
    if config.capture_width_px is not None and config.capture_height_px is not None:
        capture.set(cv2.CAP_PROP_FRAME_WIDTH, config.capture_width_px)
        capture.set(cv2.CAP_PROP_FRAME_HEIGHT, config.capture_height_px)
    # Frames queued in the driver would be stamped late; not every backend honours this.
    capture.set(cv2.CAP_PROP_BUFFERSIZE, 1)


def _open_recording(source: str, factory: CaptureFactory):
    if "%" in source:
        pattern = Path(re.sub(r"%0?\d*d", "*", source))
        if not any(pattern.parent.glob(pattern.name)):
            raise DeviceUnavailable(
                DEVICE,
                f"no frames match the image sequence {source!r}",
                "check the folder and the pattern (e.g. frames/%04d.png)",
            )
    elif not Path(source).is_file():
        raise DeviceUnavailable(DEVICE, f"recording {source!r} not found", "check the path")
    capture = factory(source, cv2.CAP_ANY)
    if capture is None or not capture.isOpened():
        raise DeviceUnavailable(
            DEVICE, f"OpenCV cannot read {source!r}", "use a video OpenCV decodes (MJPG or H.264 .avi/.mp4) or PNG frames"
        )
    return capture
