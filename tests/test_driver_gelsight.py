"""GelSight Mini driver: the real OpenCV capture path on recordings, and device lookup on a fake sysfs.

No camera is needed: a video file and a PNG sequence go through the same
``cv2.VideoCapture`` reads as the device; the device search reads a sysfs tree
built in ``tmp_path``, and a capture factory maps "device index 3" to a recording.
"""

from __future__ import annotations

import itertools
import time

import cv2
import numpy as np
import pytest
from hardware_fakes import collect_frames

from tactilab.robot.drivers.errors import DeviceUnavailable
from tactilab.robot.drivers.gelsight_mini import (
    FrameRateLimiter,
    GelSightMini,
    GelSightMiniConfig,
    discover_gelsight,
    gelsight_status,
)
from tactilab.robot.interfaces import SensorFrame

RAW_H, RAW_W = 240, 320
N_FRAMES = 10
BORDER_PX = 30
"""Pure-green rim drawn in every raw frame; the 1/7 crop (34 rows, 45 columns) must remove it."""


def raw_frame(k: int) -> np.ndarray:
    """BGR test frame ``k``: blue grows left→right, red grows top→bottom, green carries the frame number."""
    rows = np.linspace(0, 255, RAW_H)[:, None] * np.ones((1, RAW_W))
    cols = np.ones((RAW_H, 1)) * np.linspace(0, 255, RAW_W)[None, :]
    bgr = np.stack([cols, np.full((RAW_H, RAW_W), 15.0 * k + 20.0), rows], axis=2).astype(np.uint8)
    for rim in (bgr[:BORDER_PX], bgr[-BORDER_PX:], bgr[:, :BORDER_PX], bgr[:, -BORDER_PX:]):
        rim[...] = (0, 255, 0)
    return bgr


def expected_frame(bgr: np.ndarray) -> np.ndarray:
    """Crop 1/7 per side, to RGB, area-resize to 160 x 120: written out here, independently of the driver."""
    r, c = RAW_H // 7, RAW_W // 7
    rgb = cv2.cvtColor(bgr[r : RAW_H - r, c : RAW_W - c], cv2.COLOR_BGR2RGB)
    return cv2.resize(rgb, (160, 120), interpolation=cv2.INTER_AREA)


@pytest.fixture
def png_pattern(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(N_FRAMES):
        assert cv2.imwrite(str(folder / f"{k:04d}.png"), raw_frame(k))
    return str(folder / "%04d.png")


@pytest.fixture
def avi_path(tmp_path):
    path = tmp_path / "gel.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (RAW_W, RAW_H))
    assert writer.isOpened()
    for k in range(N_FRAMES):
        writer.write(raw_frame(k))
    writer.release()
    return str(path)


def fake_clock(start: float = 100.0, step: float = 0.5):
    ticks = itertools.count()
    return lambda: start + step * next(ticks)


def check_stream(received, sensor: GelSightMini) -> list[np.ndarray]:
    assert sensor.error is None
    assert sensor.exhausted
    assert sensor.frames == N_FRAMES == len(received)
    stamps = [t for _, t, _ in received]
    assert stamps == [100.0 + 0.5 * k for k in range(N_FRAMES)]  # one clock reading per frame, right after it
    frames = []
    for k, (name, t, payload) in enumerate(received):
        assert name == "gelsight"
        assert isinstance(payload, SensorFrame)
        assert payload.index == k and payload.t_s == t
        assert payload.data.shape == (120, 160, 3) and payload.data.dtype == np.uint8
        frames.append(payload.data)
    assert sensor.latest() is received[-1][2]
    return frames


def check_colour_order_and_crop(frame: np.ndarray) -> None:
    """RGB order by content, not by formula: red rises down the image, blue rises to the right."""
    red_by_row, blue_by_col = frame[:, :, 0].mean(axis=1), frame[:, :, 2].mean(axis=0)
    assert red_by_row[-1] - red_by_row[0] > 100 and np.all(np.diff(red_by_row) >= -3)
    assert blue_by_col[-1] - blue_by_col[0] > 100 and np.all(np.diff(blue_by_col) >= -3)
    rim = (frame[:, :, 1] > 220) & (frame[:, :, 0] < 60) & (frame[:, :, 2] < 60)
    assert not rim.any(), "the green rim should be cropped away"


def test_png_sequence_matches_the_reference_pipeline_exactly(png_pattern):
    sensor = GelSightMini(GelSightMiniConfig(source=png_pattern), clock=fake_clock())
    frames = check_stream(collect_frames(sensor, N_FRAMES + 1, timeout_s=5.0), sensor)
    for k, frame in enumerate(frames):
        np.testing.assert_array_equal(frame, expected_frame(raw_frame(k)))
    check_colour_order_and_crop(frames[0])
    assert sensor.source_label == png_pattern


def test_mjpg_video_within_compression_tolerance(avi_path):
    sensor = GelSightMini(GelSightMiniConfig(source=avi_path), clock=fake_clock())
    frames = check_stream(collect_frames(sensor, N_FRAMES + 1, timeout_s=5.0), sensor)
    for k, frame in enumerate(frames):
        diff = np.abs(frame.astype(int) - expected_frame(raw_frame(k)).astype(int))
        assert diff.mean() < 3.0 and np.percentile(diff, 99) < 15
        assert abs(frame[:, :, 1].mean() - (15.0 * k + 20.0)) < 4  # frames arrive in order
    check_colour_order_and_crop(frames[-1])


def test_realtime_replay_is_paced_at_rate_hz(png_pattern):
    sensor = GelSightMini(GelSightMiniConfig(source=png_pattern, realtime=True, rate_hz=100.0))
    started = time.monotonic()
    received = collect_frames(sensor, N_FRAMES + 1, timeout_s=5.0)
    stamps = np.array([t for _, t, _ in received])
    assert len(stamps) == N_FRAMES and np.all(np.diff(stamps) > 0)
    # Paced frames are never early: the last one cannot leave before its slot, however loaded the
    # machine (a late frame may be followed by catch-up frames, so gaps alone say nothing).
    assert stamps[-1] - started >= 0.9 * (N_FRAMES - 1) / 100.0


def write_sysfs(root, names: dict[int, str]):
    for index, name in names.items():
        (root / f"video{index}").mkdir(parents=True)
        (root / f"video{index}" / "name").write_text(name + "\n")
    (root / "not-a-video").mkdir()


def test_discovery_by_name_takes_the_lowest_index_that_opens(tmp_path, png_pattern):
    sysfs = tmp_path / "sysfs"
    write_sysfs(
        sysfs,
        {
            0: "Integrated Camera: Integrated C",
            1: "GelSight Mini R0B 28J3-CWXU: Ge",
            3: "gelsight mini R0B 28J3-CWXU: Ge",
            10: "GelSight Mini R0B 2BG8-ABCD: Ge",
        },
    )
    assert discover_gelsight(sysfs) == [
        (1, "GelSight Mini R0B 28J3-CWXU: Ge"),
        (3, "gelsight mini R0B 28J3-CWXU: Ge"),
        (10, "GelSight Mini R0B 2BG8-ABCD: Ge"),
    ]
    tried = []

    def factory(index, api):
        tried.append(index)
        # index 1 plays the metadata node, which does not open as a camera
        return cv2.VideoCapture(png_pattern) if index == 3 else cv2.VideoCapture()

    config = GelSightMiniConfig(throttle=False)
    sensor = GelSightMini(config, clock=fake_clock(), sysfs_root=sysfs, dev_root=tmp_path / "dev", capture_factory=factory)
    received = collect_frames(sensor, N_FRAMES + 1, timeout_s=5.0)
    assert tried == [1, 3]
    assert "video3" in sensor.source_label and "28J3" in sensor.source_label
    assert len(received) == N_FRAMES
    np.testing.assert_array_equal(received[4][2].data, expected_frame(raw_frame(4)))
    # a device that stops giving frames is an error, not the end of a recording
    assert sensor.error is not None and "\n" not in sensor.error and "video3" in sensor.error

    ok, line = gelsight_status(config, sysfs_root=sysfs, dev_root=tmp_path / "dev", capture_factory=factory)
    assert ok and "video3" in line


def test_device_frames_are_throttled_to_rate_hz(tmp_path, png_pattern):
    sysfs = tmp_path / "sysfs"
    write_sysfs(sysfs, {2: "GelSight Mini R0B 28J3-CWXU: Ge"})
    sensor = GelSightMini(
        GelSightMiniConfig(rate_hz=18.0),
        clock=fake_clock(0.0, 1 / 25),
        sysfs_root=sysfs,
        dev_root=tmp_path / "dev",
        capture_factory=lambda index, api: cv2.VideoCapture(png_pattern),
    )
    received = collect_frames(sensor, N_FRAMES + 1, timeout_s=5.0)
    # camera frames at 0, 40, ... 360 ms; each 55.6 ms slot of the 18 Hz grid takes the nearest one
    assert [round(t * 1000) for _, t, _ in received] == [0, 40, 120, 160, 200, 280, 320]
    assert [p.index for _, _, p in received] == list(range(7))


def test_rate_limiter_mean_rate_and_no_drops_at_equal_rates():
    limiter = FrameRateLimiter(18.0)
    assert sum(limiter.admit(k / 25.0) for k in range(250)) in (180, 181)
    jitter = np.random.default_rng(0).uniform(-0.004, 0.004, 200)
    limiter = FrameRateLimiter(25.0)
    assert all(limiter.admit(k / 25.0 + j) for k, j in enumerate(jitter))
    limiter = FrameRateLimiter(18.0)
    assert limiter.admit(0.0) and limiter.admit(5.0) and not limiter.admit(5.02)  # a stall restarts the grid


def test_no_device_with_that_name_is_one_line(tmp_path):
    sysfs = tmp_path / "sysfs"
    write_sysfs(sysfs, {0: "Integrated Camera: Integrated C"})
    sensor = GelSightMini(sysfs_root=sysfs, capture_factory=lambda *a: pytest.fail("nothing should be opened"))
    with pytest.raises(DeviceUnavailable) as info:
        sensor.start()
    text = str(info.value)
    assert "\n" not in text
    assert text.startswith("GelSight Mini: no video device named 'GelSight Mini' found")
    assert "USB cable" in text and "'video' group" in text
    assert not sensor.running
    ok, line = gelsight_status(sysfs_root=sysfs)
    assert not ok and line == text


def test_device_that_will_not_open_and_missing_sysfs(tmp_path):
    sysfs = tmp_path / "sysfs"
    write_sysfs(sysfs, {4: "GelSight Mini R0B 28J3-CWXU: Ge"})
    sensor = GelSightMini(sysfs_root=sysfs, dev_root=tmp_path / "dev", capture_factory=lambda *a: cv2.VideoCapture())
    with pytest.raises(DeviceUnavailable, match=r"video4 would not open") as info:
        sensor.start()
    assert "\n" not in str(info.value)
    ok, line = gelsight_status(sysfs_root=tmp_path / "absent")
    assert not ok and "device_index" in line


@pytest.mark.parametrize("source", ["missing.avi", "nowhere/%04d.png"])
def test_missing_recording(tmp_path, source):
    path = str(tmp_path / source)
    with pytest.raises(DeviceUnavailable) as info:
        GelSightMini(GelSightMiniConfig(source=path)).start()
    assert "\n" not in str(info.value) and path in str(info.value)


def test_unreadable_recording(tmp_path):
    path = tmp_path / "junk.avi"
    path.write_bytes(b"not a video")
    ok, line = gelsight_status(GelSightMiniConfig(source=str(path)))
    assert not ok and "OpenCV cannot read" in line and "\n" not in line


def test_config_validation():
    with pytest.raises(ValueError):
        GelSightMiniConfig(border_crop_fraction=0.5)
