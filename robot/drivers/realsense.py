"""Intel RealSense colour camera behind the :class:`~tactilab.robot.interfaces.Sensor` interface.

The colour stream is requested as ``rgb8`` so frames are already RGB, and they are
recorded at the camera's full size: the centre crop to the simulator's view is a
preprocessing step of the policy (``ImageSpec.roi_hw``), not the driver's. ``pyrealsense2`` is imported only when
the camera is started or probed, so this module imports anywhere.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from types import ModuleType
from typing import Callable

import numpy as np

from tactilab.robot.drivers.errors import DeviceUnavailable, first_line, import_driver_module
from tactilab.robot.drivers.streaming import StreamingSensor

DEVICE = "RealSense"
"""How errors and ``tactilab doctor`` name the device."""
_NO_CAMERA_FIX = "check the USB 3 cable/port and `rs-enumerate-devices`"


@dataclass(frozen=True)
class RealSenseConfig:
    """Which RealSense to open and the colour mode to stream."""

    serial: str | None = None
    """Serial number of the camera to open (``rs-enumerate-devices`` lists it); None: the first one found."""
    width_px: int = 640
    height_px: int = 480
    """Colour stream size (px); recorded uncropped."""
    fps: int = 30
    """Colour frame rate (frames/s); also the sensor's nominal ``rate_hz``."""
    timeout_ms: int = 1000
    """How long one ``wait_for_frames`` may block (ms) before the stream counts as lost.
    Keep it under ``StreamingSensor.stop``'s 2 s join so a stop never leaves the thread behind."""


def load_pyrealsense2() -> ModuleType:
    """``pyrealsense2``, or :class:`DeviceUnavailable` naming ``pip install 'tactilab[realsense]'``."""
    return import_driver_module("pyrealsense2", DEVICE, "pyrealsense2", "realsense")


def realsense_status(config: RealSenseConfig = RealSenseConfig(), *, rs_module: ModuleType | None = None) -> tuple[bool, str]:
    """Whether the configured camera is connected, and one line saying so (for ``tactilab doctor``).

    Only lists devices (``rs.context().query_devices()``); no stream is started.
    """
    try:
        rs = rs_module or load_pyrealsense2()
        cameras = _connected_cameras(rs)
    except DeviceUnavailable as exc:
        return False, str(exc)
    except Exception as exc:  # noqa: BLE001 — librealsense errors (USB, permissions) become one line
        return False, f"{DEVICE}: cannot list cameras ({first_line(exc)}) — {_NO_CAMERA_FIX}"
    if not cameras:
        return False, str(DeviceUnavailable(DEVICE, "no RealSense camera connected", _NO_CAMERA_FIX))
    chosen = [c for c in cameras if config.serial is None or c["serial"] == config.serial]
    if not chosen:
        return False, str(_serial_missing(config.serial, cameras))
    camera = chosen[0]
    usb = f", USB {camera['usb']}" if camera["usb"] else ""
    others = f"; {len(cameras)} cameras connected" if len(cameras) > 1 else ""
    return True, f"{DEVICE}: {camera['name']} (serial {camera['serial']}{usb}) connected{others}"


class RealSenseCamera(StreamingSensor):
    """The RealSense colour stream as ``"realsense"``: RGB uint8 (480, 640, 3) at 30 Hz, uncropped.

    Every frame is a copy (librealsense reuses the frame's memory once it is released)
    stamped with ``clock()`` right after ``wait_for_frames`` returns. ``rs_module``
    replaces the ``pyrealsense2`` import (tests fake the library with it).
    """

    def __init__(
        self,
        config: RealSenseConfig = RealSenseConfig(),
        clock: Callable[[], float] = time.monotonic,
        *,
        rs_module: ModuleType | None = None,
    ):
        super().__init__("realsense", config.fps, (config.height_px, config.width_px, 3), np.uint8, clock)
        self.config = config
        self._rs_module = rs_module
        self._pipeline = None

    def _open(self) -> None:
        rs = self._rs_module or load_pyrealsense2()
        # pipeline.start() waits 15 s for a camera to appear before it gives up; listing takes 0.1 s
        missing = self._missing_camera(rs)
        if missing is not None:
            raise missing
        cfg = self.config
        rs_config = rs.config()
        if cfg.serial is not None:
            rs_config.enable_device(cfg.serial)
        rs_config.enable_stream(rs.stream.color, cfg.width_px, cfg.height_px, rs.format.rgb8, cfg.fps)
        pipeline = rs.pipeline()
        try:
            pipeline.start(rs_config)
        except RuntimeError as exc:
            raise self._start_error(rs, exc) from None
        self._pipeline = pipeline

    def _read(self) -> bool:
        pipeline = self._pipeline
        if pipeline is None:
            return True
        try:
            frames = pipeline.wait_for_frames(self.config.timeout_ms)
        except RuntimeError as exc:
            if self._stop.is_set():
                return True  # the pipeline is being stopped under us
            raise RuntimeError(
                f"no colour frame within {self.config.timeout_ms} ms: {first_line(exc)}; check the USB 3 cable"
            ) from None
        t_s = self.clock()
        colour = frames.get_color_frame()
        if not colour:
            return True  # a frameset without colour (another stream's timing); the next one has it
        data = np.asanyarray(colour.get_data())
        if data.shape != self.frame_shape:
            raise RuntimeError(f"colour frame is {data.shape}, expected {self.frame_shape}")
        self._deliver(t_s, data.copy())
        return True

    def _close(self) -> None:
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None:
            try:
                pipeline.stop()
            except RuntimeError:
                pass  # already stopped, or the camera was unplugged: nothing left to release

    def _missing_camera(self, rs: ModuleType) -> DeviceUnavailable | None:
        """The error when no camera, or not the configured one, is connected; None when it is (or listing fails)."""
        try:
            cameras = _connected_cameras(rs)
        except Exception:  # noqa: BLE001 — let start() report what is wrong
            return None
        if not cameras:
            return DeviceUnavailable(DEVICE, "no RealSense camera connected", _NO_CAMERA_FIX)
        if self.config.serial is not None and self.config.serial not in [c["serial"] for c in cameras]:
            return _serial_missing(self.config.serial, cameras)
        return None

    def _start_error(self, rs: ModuleType, exc: RuntimeError) -> DeviceUnavailable:
        """Word a failed ``pipeline.start`` for the operator from what is connected now."""
        missing = self._missing_camera(rs)
        if missing is not None:
            return missing
        if "no device connected" in str(exc).lower():
            return DeviceUnavailable(DEVICE, "no RealSense camera connected", _NO_CAMERA_FIX)
        cfg = self.config
        return DeviceUnavailable(
            DEVICE,
            f"cannot stream colour {cfg.width_px}x{cfg.height_px} rgb8 at {cfg.fps} fps ({first_line(exc)})",
            "close other programs using the camera (realsense-viewer), use a USB 3 port, "
            "and pick a mode `rs-enumerate-devices` lists",
        )


def _connected_cameras(rs: ModuleType) -> list[dict[str, str]]:
    """Name, serial and USB type of every connected RealSense."""
    cameras = []
    for device in rs.context().query_devices():
        cameras.append(
            {
                "name": _device_info(rs, device, "name") or "RealSense",
                "serial": _device_info(rs, device, "serial_number"),
                "usb": _device_info(rs, device, "usb_type_descriptor"),
            }
        )
    return cameras


def _device_info(rs: ModuleType, device, key: str) -> str:
    """One ``rs.camera_info`` field of ``device`` as text; empty when the camera does not report it."""
    field = getattr(rs.camera_info, key)
    return str(device.get_info(field)) if device.supports(field) else ""


def _serial_missing(serial: str | None, cameras: list[dict[str, str]]) -> DeviceUnavailable:
    connected = ", ".join(f"{c['name']} {c['serial']}" for c in cameras)
    return DeviceUnavailable(
        DEVICE,
        f"no RealSense with serial {serial!r} (connected: {connected})",
        "set the serial that `rs-enumerate-devices` shows, or leave it empty for the first camera",
    )
