"""Fakes of the vendor libraries at the driver boundary, for the hardware tests.

No software Panda or RealSense exists, so the Franka and RealSense drivers are tested
against minimal stand-ins of ``panda_py`` and ``pyrealsense2`` whose names and calling
conventions mirror panda-python 1.1.1 and librealsense 2.5x (tests/test_driver_realsense.py
checks the RealSense names against the real library where it is importable). GelSight and
Evetac need no fake: their tests read files through the real OpenCV / dv-processing paths.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
import types
from types import SimpleNamespace

import numpy as np


def column_major(rotation: np.ndarray, translation) -> list[float]:
    """A 4×4 transform flattened column-major, the way libfranka sends O_T_EE."""
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:3, 3] = translation
    return m.flatten(order="F").tolist()


ROT_Z_90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
START = (0.5, 0.0, 0.3)


class FakeImpedance:
    """panda_py.controllers.CartesianImpedance: records its gains and every set_control."""

    def __init__(self, impedance=None, damping_ratio=1.0, nullspace_stiffness=0.5, filter_coeff=1.0):
        self.impedance = np.array(impedance)
        self.damping_ratio = damping_ratio
        self.nullspace_stiffness = nullspace_stiffness
        self.filter_coeff = filter_coeff
        self.calls: list[tuple[float, np.ndarray, np.ndarray]] = []
        self.fail_with: Exception | None = None

    def set_control(self, position, orientation, q_nullspace=None):
        if self.fail_with is not None:
            error, self.fail_with = self.fail_with, None
            raise error
        self.calls.append((time.monotonic(), np.array(position, dtype=float), np.array(orientation, dtype=float)))

    def positions(self) -> np.ndarray:
        return np.array([c[1] for c in list(self.calls)])


class FakePanda:
    """panda_py.Panda: one robot whose state the test edits; logs the calls that change control."""

    connect_error: Exception | None = None
    instances: list["FakePanda"] = []

    def __init__(self, hostname, name="panda", realtime_config=None):
        if FakePanda.connect_error is not None:
            raise FakePanda.connect_error
        self.hostname = hostname
        self.o_t_ee = column_major(ROT_Z_90, START)
        self.wrench = [0.0] * 6
        self.log: list[str] = []
        self.controllers: list[FakeImpedance] = []
        self.moving = False
        self.error: Exception | None = None
        self._lock = threading.Lock()
        FakePanda.instances.append(self)

    def get_state(self):
        with self._lock:
            return types.SimpleNamespace(
                q=[0.0, -0.78, 0.0, -2.36, 0.0, 1.57, 0.78],
                dq=[0.0] * 7,
                O_T_EE=list(self.o_t_ee),
                O_F_ext_hat_K=list(self.wrench),
                current_errors=[],
                last_motion_errors=[],
            )

    def start_controller(self, controller):
        self.log.append("start_controller")
        self.controllers.append(controller)
        self.moving = True

    def stop_controller(self):
        self.log.append("stop_controller")
        self.moving = False

    def teaching_mode(self, active, damping=None):
        self.log.append(f"teaching_mode({active})")
        self.moving = bool(active)

    def is_moving(self):
        return self.moving

    def raise_error(self):
        if self.error is not None:
            error, self.error = self.error, None
            raise error

    def reflex(self, message: str) -> None:
        """What panda-py does on a libfranka error: the C++ loop ends and stores the exception."""
        self.error = RuntimeError(message)
        self.moving = False


def fake_panda_py():
    FakePanda.connect_error = None
    FakePanda.instances = []
    return types.SimpleNamespace(Panda=FakePanda, controllers=types.SimpleNamespace(CartesianImpedance=FakeImpedance))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FakeRealSense:
    """The part of ``pyrealsense2`` the driver uses; one instance is one machine's library."""

    stream = SimpleNamespace(color="stream.color", depth="stream.depth")
    format = SimpleNamespace(rgb8="format.rgb8", bgr8="format.bgr8")
    camera_info = SimpleNamespace(
        name="camera_info.name", serial_number="camera_info.serial_number", usb_type_descriptor="camera_info.usb_type_descriptor"
    )

    def __init__(
        self, cameras=(("Intel RealSense D405", "130322270000"),), frames=(), start_error=None, loop_at_hz: float | None = None
    ):
        """``loop_at_hz``: serve ``frames`` over and over at this rate, as a running camera does
        (otherwise each frame once, as fast as asked, then a timeout)."""
        self.cameras = list(cameras)
        self.frames = list(frames)
        self.loop_at_hz = loop_at_hz
        self.start_error = start_error
        self.configs, self.pipelines = [], []
        fake = self

        class config:
            def __init__(self):
                self.devices, self.streams = [], []
                fake.configs.append(self)

            def enable_device(self, serial):
                self.devices.append(serial)

            def enable_stream(self, *args):
                self.streams.append(args)

        class pipeline:
            def __init__(self):
                self.started, self.stopped, self.timeouts = None, False, []
                self.buffer = None
                fake.pipelines.append(self)

            def start(self, cfg):
                wanted = cfg.devices[0] if cfg.devices else None
                if fake.start_error or not any(wanted in (None, s) for _, s in fake.cameras):
                    raise RuntimeError(fake.start_error or "No device connected")
                self.started = cfg

            def wait_for_frames(self, timeout_ms=5000):
                self.timeouts.append(timeout_ms)
                if self.started is None:
                    raise RuntimeError("wait_for_frames cannot be called before start()")
                if not fake.frames:
                    raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
                if fake.loop_at_hz:
                    time.sleep(1.0 / fake.loop_at_hz)
                    fake.frames.append(fake.frames[0])
                image = fake.frames.pop(0)
                # librealsense hands out a view of a pooled buffer that the next frame overwrites
                if self.buffer is None or self.buffer.shape != image.shape:
                    self.buffer = np.empty_like(image)
                self.buffer[...] = image
                return FakeFrameset(None if image.size == 0 else memoryview(self.buffer))

            def stop(self):
                if self.started is None or self.stopped:
                    raise RuntimeError("stop() cannot be called before start()")
                self.stopped = True

        class context:
            def query_devices(self):
                return [FakeDevice(name, serial) for name, serial in fake.cameras]

        self.config, self.pipeline, self.context = config, pipeline, context


class FakeDevice:
    def __init__(self, name, serial):
        self._info = {"camera_info.name": name, "camera_info.serial_number": serial, "camera_info.usb_type_descriptor": "3.2"}

    def supports(self, field):
        return field in self._info

    def get_info(self, field):
        return self._info[field]


class FakeFrame:
    def __init__(self, buffer):
        self._buffer = buffer

    def __bool__(self):
        return self._buffer is not None

    def get_data(self):
        return self._buffer


class FakeFrameset:
    def __init__(self, buffer):
        self._colour = FakeFrame(buffer)

    def get_color_frame(self):
        return self._colour


def write_event_recording(path, timestamps_us, x, y, positive, resolution=(640, 480)) -> None:
    """An aedat4 event recording written with dv-processing's own writer (Evetac driver tests)."""
    import dv_processing as dv

    store = dv.EventStore()
    for t, u, v, p in zip(timestamps_us.tolist(), x.tolist(), y.tolist(), positive.tolist()):
        store.push_back(t, u, v, bool(p))
    writer = dv.io.MonoCameraWriter(str(path), dv.io.MonoCameraWriter.EventOnlyConfig("DVXplorer_SIM0001", resolution))
    writer.writeEvents(store)
    del writer  # the file is completed when the writer goes


def collect_frames(sensor, frames: int, timeout_s: float) -> list[tuple[str, float, object]]:
    """Run a driver (a StreamingSensor) until ``frames`` arrived, its source ended or ``timeout_s``;
    returns every ``(stream, t_s, payload)`` it published."""
    received = []
    sensor.set_sink(lambda name, t, payload: received.append((name, t, payload)))
    sensor.start()
    try:
        sensor.wait_frames(frames, timeout_s=timeout_s)
    finally:
        sensor.stop()
    return received


def write_media(folder) -> tuple[str, str]:
    """A 10-s GelSight image sequence (180 PNG frames) and a 10-s Evetac recording of sparse events."""
    import cv2

    frames = folder / "gelsight"
    frames.mkdir()
    yy, xx = np.mgrid[0:240, 0:320]
    for i in range(180):
        image = np.dstack([(xx + i) % 256, yy % 256, np.full_like(xx, 128)]).astype(np.uint8)
        cv2.imwrite(str(frames / f"{i:04d}.png"), image)
    rng = np.random.default_rng(0)
    n = 20_000
    t_us = np.sort(rng.integers(0, 10_000_000, n))
    events = folder / "evetac.aedat4"
    write_event_recording(events, t_us, rng.integers(0, 640, n), rng.integers(0, 480, n), rng.integers(0, 2, n))
    return str(frames / "%04d.png"), str(events)


@contextlib.contextmanager
def hardware_boundary(folder):
    """A lab's real cell as far as this machine can have one; yields the hardware description (TOML).

    GelSight and Evetac read recorded files through their real libraries (paced in real time);
    ``panda_py`` and ``pyrealsense2`` are the fakes above, put in ``sys.modules``; the FCI
    command port is a real listening socket on 127.0.0.1.
    """
    import sys

    from tactilab.robot.drivers import panda_connect

    fci = socket.socket()
    fci.bind(("127.0.0.1", 0))
    fci.listen(16)
    panda_py = fake_panda_py()
    colour = [np.full((480, 640, 3), v, np.uint8) for v in (40, 120, 200)]
    gelsight, evetac = write_media(folder)
    toml = folder / "hardware.toml"
    toml.write_text(
        f'[panda]\nrobot_ip = "127.0.0.1"\n[gelsight]\nsource = "{gelsight}"\nrealtime = true\n'
        f'[evetac]\nsource = "{evetac}"\nrealtime = true\n[realsense]\n'
    )
    import pytest

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(panda_connect, "FCI_COMMAND_PORT", fci.getsockname()[1])
        mp.setitem(sys.modules, "panda_py", panda_py)
        mp.setitem(sys.modules, "panda_py.controllers", panda_py.controllers)
        mp.setitem(sys.modules, "pyrealsense2", FakeRealSense(frames=colour, loop_at_hz=30.0))
        try:
            yield toml
        finally:
            fci.close()
