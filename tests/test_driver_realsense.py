"""RealSense driver against a fake of the ``pyrealsense2`` API.

No software RealSense device exists (librealsense can only replay .bag recordings,
which need a recorded camera), so these tests fake the library boundary: a small
stand-in module with ``pipeline``, ``config``, ``context``, ``stream``, ``format``
and ``camera_info`` that records what the driver asks for and serves frames from
a list. What the fake claims about the real library (names, "No device connected"
at start, frame buffers that are reused) is checked against ``pyrealsense2``
itself in the last tests where that package is importable.
"""

from __future__ import annotations

import itertools
import sys

import numpy as np
import pytest
from hardware_fakes import FakeRealSense, collect_frames

from tactilab.robot.drivers.errors import DeviceUnavailable
from tactilab.robot.drivers.realsense import RealSenseCamera, RealSenseConfig, load_pyrealsense2, realsense_status
from tactilab.robot.interfaces import SensorFrame


def colour_images(count: int) -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    return [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(count)]


def test_requests_colour_640x480_rgb8_30fps_and_delivers_uncropped_copies():
    images = colour_images(3)
    rs = FakeRealSense(frames=images)
    ticks = itertools.count()
    camera = RealSenseCamera(clock=lambda: 10.0 + next(ticks) / 30.0, rs_module=rs)
    assert (camera.name, camera.rate_hz, camera.frame_shape) == ("realsense", 30.0, (480, 640, 3))
    received = collect_frames(camera, 4, timeout_s=3.0)

    (cfg,) = rs.configs
    assert cfg.devices == []  # no serial: the first camera
    assert cfg.streams == [("stream.color", 640, 480, "format.rgb8", 30)]
    assert rs.pipelines[0].started is cfg and rs.pipelines[0].stopped
    assert set(rs.pipelines[0].timeouts) == {1000}

    assert [(name, t) for name, t, _ in received] == [("realsense", 10.0 + k / 30.0) for k in range(3)]
    for k, (_, _, frame) in enumerate(received):
        assert isinstance(frame, SensorFrame) and frame.index == k
        assert frame.data.shape == (480, 640, 3) and frame.data.dtype == np.uint8
        # equal to the source although the fake's buffer has been overwritten since: a copy
        np.testing.assert_array_equal(frame.data, images[k])
    assert camera.latest() is received[-1][2]


def test_serial_is_passed_to_enable_device():
    rs = FakeRealSense(cameras=[("Intel RealSense D405", "111"), ("Intel RealSense D435", "222")], frames=colour_images(1))
    camera = RealSenseCamera(RealSenseConfig(serial="222", timeout_ms=200), rs_module=rs)
    collect_frames(camera, 2, timeout_s=3.0)
    assert rs.configs[0].devices == ["222"]
    assert camera.frames == 1
    assert set(rs.pipelines[0].timeouts) == {200}


def test_timeout_is_a_one_line_error_on_the_sensor():
    rs = FakeRealSense(frames=colour_images(2))
    camera = RealSenseCamera(rs_module=rs)
    collect_frames(camera, 3, timeout_s=3.0)
    assert camera.frames == 2 and not camera.running and not camera.exhausted
    assert camera.error is not None and "\n" not in camera.error
    assert camera.error.startswith("realsense: capture stopped (no colour frame within 1000 ms")
    assert "Frame didn't arrive" in camera.error


def test_frameset_without_colour_is_skipped_and_a_wrong_size_is_an_error():
    images = [np.zeros((0, 0, 3), np.uint8), *colour_images(1), np.zeros((240, 320, 3), np.uint8)]
    camera = RealSenseCamera(rs_module=FakeRealSense(frames=images))
    collect_frames(camera, 3, timeout_s=3.0)
    assert camera.frames == 1
    assert "(240, 320, 3)" in camera.error and "\n" not in camera.error


NO_CAMERA = "RealSense: no RealSense camera connected — check the USB 3 cable/port and `rs-enumerate-devices`"


def test_no_camera_at_start_is_device_unavailable():
    rs = FakeRealSense(cameras=[])
    camera = RealSenseCamera(rs_module=rs)
    with pytest.raises(DeviceUnavailable) as info:
        camera.start()
    assert str(info.value) == NO_CAMERA
    assert rs.pipelines == []  # decided from the device list: the real start() would wait 15 s first
    assert not camera.running
    camera.stop()  # stopping what never started is harmless
    assert realsense_status(rs_module=FakeRealSense(cameras=[])) == (False, str(info.value))


def test_camera_gone_between_listing_and_start():
    rs = FakeRealSense(start_error="No device connected")
    with pytest.raises(DeviceUnavailable) as info:
        RealSenseCamera(rs_module=rs).start()
    assert str(info.value) == NO_CAMERA
    assert len(rs.pipelines) == 1


def test_bad_serial_names_it_and_what_is_connected():
    rs = FakeRealSense(cameras=[("Intel RealSense D405", "111")])
    with pytest.raises(DeviceUnavailable) as info:
        RealSenseCamera(RealSenseConfig(serial="999"), rs_module=rs).start()
    text = str(info.value)
    assert "\n" not in text and "'999'" in text and "D405 111" in text
    ok, line = realsense_status(RealSenseConfig(serial="999"), rs_module=rs)
    assert not ok and line == text


def test_unsupported_mode_is_one_line():
    rs = FakeRealSense(start_error="Couldn't resolve requests\nmore detail")
    with pytest.raises(DeviceUnavailable) as info:
        RealSenseCamera(RealSenseConfig(fps=90), rs_module=rs).start()
    text = str(info.value)
    assert "\n" not in text and "640x480 rgb8 at 90 fps (Couldn't resolve requests)" in text


def test_status_reports_the_camera():
    rs = FakeRealSense(cameras=[("Intel RealSense D405", "111"), ("Intel RealSense D435", "222")])
    assert realsense_status(rs_module=rs) == (
        True,
        "RealSense: Intel RealSense D405 (serial 111, USB 3.2) connected; 2 cameras connected",
    )
    ok, line = realsense_status(RealSenseConfig(serial="222"), rs_module=rs)
    assert ok and "D435 (serial 222" in line


def test_missing_package_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # makes `import pyrealsense2` fail
    with pytest.raises(DeviceUnavailable) as info:
        RealSenseCamera().start()
    assert str(info.value) == ("RealSense: Python package 'pyrealsense2' is not installed — pip install 'tactilab[realsense]'")
    assert realsense_status() == (False, str(info.value))


def real_pyrealsense2():
    try:
        return load_pyrealsense2()
    except DeviceUnavailable as exc:
        pytest.skip(str(exc))


def test_fake_uses_only_names_the_real_library_has():
    rs = real_pyrealsense2()
    for group in ("stream", "format", "camera_info"):
        for name in vars(getattr(FakeRealSense, group)):
            assert hasattr(getattr(rs, group), name), f"pyrealsense2.{group}.{name}"
    for cls, methods in (
        (rs.pipeline, ["start", "wait_for_frames", "stop"]),
        (rs.config, ["enable_device", "enable_stream"]),
        (rs.context, ["query_devices"]),
        (rs.device, ["supports", "get_info"]),
        (rs.composite_frame, ["get_color_frame"]),
        (rs.frame, ["get_data", "__bool__"]),
    ):
        for method in methods:
            assert hasattr(cls, method), f"pyrealsense2.{cls.__name__}.{method}"


def test_real_library_without_a_camera():
    rs = real_pyrealsense2()
    if len(rs.context().query_devices()):
        pytest.skip("a RealSense is connected")
    with pytest.raises(DeviceUnavailable, match="no RealSense camera connected"):
        RealSenseCamera().start()
    assert realsense_status()[0] is False
