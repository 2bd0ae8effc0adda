"""The real Evetac driver through the real dv-processing, without a camera.

The simulated Evetac's events of a contact episode are written into an aedat4 file by
dv-processing's own writer, read back by the driver (``source=``) and must give the
simulator's frames bit for bit. The file is written at the DVXplorer's 640 x 480: each sim
pixel (x, y) becomes a sensor pixel inside its 4 x 4 block (4x + i, 4y + j, varying i, j), so
the driver's default binning (//4) is exercised and undoes it exactly.

Time stamps: aedat4 holds integer µs. Sim window k holds events in ``(end_k - 10 ms, end_k]``;
an event at ``r`` s after its window's start is written at ``start_k_us + ceil(r * 1e6) - 1``
(clipped to the window), which keeps every event in its window and the time order (ceil is
monotonic), to within 1 µs. The driver aligns its windows to the first event, so the first
window's offsets are shifted to start at 0 µs: its events move earlier, the window does not.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import pytest

dv = pytest.importorskip("dv_processing")

from conftest import DEMO_POSE, DEMO_SEED  # noqa: E402
from hardware_fakes import write_event_recording  # noqa: E402

from tactilab.robot.drivers.errors import DeviceUnavailable  # noqa: E402
from tactilab.robot.drivers.evetac import Evetac, EvetacConfig, discover_evetac, evetac_status  # noqa: E402
from tactilab.robot.evetac_frames import EVENT_DTYPE, accumulate_window  # noqa: E402
from tactilab.robot.sim.cell import SimCellConfig, SimWorkCell  # noqa: E402
from tactilab.robot.sim.demonstrator import Demonstrator  # noqa: E402
from tactilab.robot.sim.sensors.evetac import EVENT_DTYPE as SIM_EVENT_DTYPE  # noqa: E402

BASE_US = 1_700_000_000_000_000
"""A device-like epoch for the written time stamps (µs)."""
WINDOW_US = 10_000


def _play(config: EvetacConfig, clock=lambda: 0.0, timeout_s: float = 10.0) -> dict[str, list]:
    """Run the driver on a recording to its end; every published sample by stream."""
    sensor = Evetac(config, clock=clock)
    log: dict[str, list] = {"evetac": [], "evetac_events": []}
    sensor.set_sink(lambda stream, t_s, payload: log[stream].append((t_s, payload)))
    sensor.start()
    deadline = time.monotonic() + timeout_s
    while not sensor.exhausted and sensor.error is None and time.monotonic() < deadline:
        time.sleep(0.005)
    sensor.stop()
    assert sensor.exhausted and sensor.error is None, sensor.error
    return log


@pytest.fixture(scope="module")
def sim_episode():
    """3.6 s of the example demonstration: free motion, first contact (~2.9 s), press and stroke onset."""
    cell = SimWorkCell(SimCellConfig(), DEMO_POSE, DEMO_SEED)
    frames, events = [], []

    def on_sample(stream: str, t_s: float, payload: object) -> None:
        if stream == "evetac":
            frames.append((t_s, payload.data.copy()))
        elif stream == "evetac_events":
            events.append((t_s, payload.copy()))

    cell.subscribe(on_sample)
    cell.run(3.6, driver=Demonstrator(cell))
    assert len(frames) == len(events) > 300
    assert [t for t, _ in frames] == [t for t, _ in events]
    return frames, events


def _sim_recording(path, events: list) -> tuple[list[np.ndarray], float]:
    """Write the sim windows' events to ``path``; returns each window's µs offsets and the first start (s)."""
    offsets, xs, ys, ps = [], [], [], []
    for k, (t_end, window) in enumerate(events):
        rel_s = window["t"] - (t_end - WINDOW_US * 1e-6)
        offset = np.clip(np.ceil(rel_s * 1e6).astype(np.int64) - 1, 0, WINDOW_US - 1)
        if k == 0 and offset.size:
            offset -= offset[0]
        offsets.append(offset)
        block = np.arange(window.size)
        xs.append(window["x"].astype(np.int64) * 4 + block % 4)
        ys.append(window["y"].astype(np.int64) * 4 + (block // 4) % 4)
        ps.append(window["p"] > 0)
    timestamps = np.concatenate([BASE_US + k * WINDOW_US + o for k, o in enumerate(offsets)])
    write_event_recording(path, timestamps, np.concatenate(xs), np.concatenate(ys), np.concatenate(ps))
    return offsets, events[0][0] - WINDOW_US * 1e-6


def test_sim_frames_are_the_shared_accumulation_of_their_events(sim_episode):
    """The simulator's frame is accumulate_window(its events): one frame definition for sim and hardware."""
    frames, events = sim_episode
    assert np.dtype(SIM_EVENT_DTYPE) == EVENT_DTYPE
    for (_, frame), (_, window) in zip(frames, events):
        np.testing.assert_array_equal(accumulate_window(window, 120, 160), frame)


def test_driver_reads_a_dv_recording_of_sim_events_into_the_sims_frames(sim_episode, tmp_path):
    """dv writer → aedat4 → driver: every frame bit-identical to the sim's, events equal, times within 1 µs."""
    frames, events = sim_episode
    path = tmp_path / "sim_episode.aedat4"
    offsets, start_s = _sim_recording(path, events)
    log = _play(EvetacConfig(source=str(path)), clock=lambda: start_s)

    got_frames, got_events = log["evetac"], log["evetac_events"]
    assert len(got_frames) == len(frames) and len(got_events) == len(events)
    for k, ((t_sim, frame), (t_got, sample)) in enumerate(zip(frames, got_frames)):
        assert sample.index == k and sample.data.shape == (120, 160) and sample.data.dtype == np.uint8
        np.testing.assert_array_equal(sample.data, frame, err_msg=f"window {k}")
        assert t_got == pytest.approx(t_sim, abs=1e-9)
    for k, ((t_sim, window), (t_got, got)) in enumerate(zip(events, got_events)):
        assert got.dtype == EVENT_DTYPE and t_got == pytest.approx(t_sim, abs=1e-9)
        for field in ("x", "y", "p"):
            np.testing.assert_array_equal(got[field], window[field], err_msg=f"window {k} {field}")
        expected_t = start_s + (k * WINDOW_US + offsets[k]) * 1e-6
        np.testing.assert_allclose(got["t"], expected_t, rtol=0, atol=1e-9)
        if k > 0:
            assert np.all(np.abs(got["t"] - window["t"]) <= 1e-6 + 1e-9)
    # Not a trivial comparison: the contact bursts are in there.
    counts = np.array([len(w) for _, w in events])
    assert counts.max() > 5 * np.median(counts)


def _noise_and_burst(path, rng) -> dict:
    """1 s of isolated background events over the whole sensor plus a 20 ms burst in a 6 x 6 px patch."""
    n_noise, n_burst = 20_000, 1_500
    t_noise = rng.integers(0, 1_000_000, n_noise)
    t_noise[0] = 0  # the first event, where the driver's clock starts
    t_burst = rng.integers(500_000, 520_000, n_burst)
    x = np.concatenate([rng.integers(0, 640, n_noise), rng.integers(320, 326, n_burst)])
    y = np.concatenate([rng.integers(0, 480, n_noise), rng.integers(240, 246, n_burst)])
    t = np.concatenate([t_noise, t_burst])
    order = np.argsort(t, kind="stable")
    write_event_recording(path, BASE_US + t[order], x[order], y[order], rng.integers(0, 2, t.size).astype(bool))
    return {"n_noise": n_noise, "n_burst": n_burst}


def test_noise_filter_drops_isolated_events_and_keeps_a_dense_burst(tmp_path):
    """dv's background-activity filter removes > 95 % of isolated events, keeps > 90 % of a dense burst."""
    path = tmp_path / "noise.aedat4"
    sizes = _noise_and_burst(path, np.random.default_rng(7))

    def counts(noise_filter: bool) -> tuple[int, int, int]:
        log = _play(EvetacConfig(source=str(path), noise_filter=noise_filter))
        events = np.concatenate([e for _, e in log["evetac_events"]])
        # The burst patch, binned: sensor x 320..325 → 80..81, y 240..245 → 60..61; 0.5..0.52 s after start.
        in_burst = (
            (events["x"] >= 80)
            & (events["x"] <= 81)
            & (events["y"] >= 60)
            & (events["y"] <= 61)
            & (events["t"] >= 0.5 - 1e-6)
            & (events["t"] < 0.52)
        )
        return int(np.count_nonzero(~in_burst)), int(np.count_nonzero(in_burst)), len(log["evetac"])

    noise_off, burst_off, frames_off = counts(False)
    noise_on, burst_on, frames_on = counts(True)
    # Windows follow the raw stream: filtering changes what is in a frame, not which frames there are.
    assert frames_on == frames_off == 100
    assert noise_off + burst_off == sizes["n_noise"] + sizes["n_burst"]
    assert burst_off >= sizes["n_burst"]
    assert noise_on < 0.05 * noise_off
    assert burst_on > 0.9 * burst_off


def _assert_one_line(error: DeviceUnavailable, *parts: str) -> None:
    text = str(error)
    assert "\n" not in text and text.startswith("Evetac: ") and "Stacktrace" not in text
    for part in parts:
        assert part in text


def test_no_camera_is_one_line_naming_the_evetac():
    if dv.io.camera.discover():
        pytest.skip("a dv camera is connected")
    assert discover_evetac() == []
    with pytest.raises(DeviceUnavailable) as caught:
        Evetac(EvetacConfig()).start()
    _assert_one_line(caught.value, "no DVXplorer camera found", "udev")
    usable, reason = evetac_status(EvetacConfig())
    assert not usable and reason == str(caught.value)


def test_bad_sources_are_one_line(tmp_path):
    missing = tmp_path / "missing.aedat4"
    with pytest.raises(DeviceUnavailable) as caught:
        Evetac(EvetacConfig(source=str(missing))).start()
    _assert_one_line(caught.value, "missing.aedat4", "not found")
    assert evetac_status(EvetacConfig(source=str(missing))) == (False, str(caught.value))

    garbage = tmp_path / "garbage.aedat4"
    garbage.write_bytes(b"not an aedat4 file")
    with pytest.raises(DeviceUnavailable) as caught:
        Evetac(EvetacConfig(source=str(garbage))).start()
    _assert_one_line(caught.value, "garbage.aedat4")

    small = tmp_path / "small.aedat4"
    one = np.ones(1, np.int64)
    write_event_recording(small, BASE_US * one, one, one, one.astype(bool), resolution=(160, 120))
    with pytest.raises(DeviceUnavailable) as caught:
        Evetac(EvetacConfig(source=str(small))).start()
    _assert_one_line(caught.value, "160 x 120", "sensor_width_px")
    assert evetac_status(EvetacConfig(source=str(small), sensor_width_px=160, sensor_height_px=120))[0]


def test_missing_package_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "dv_processing", None)
    with pytest.raises(DeviceUnavailable) as caught:
        Evetac(EvetacConfig()).start()
    _assert_one_line(caught.value, "dv-processing", "pip install 'tactilab[evetac]'")


def test_config_rate_and_binning():
    sensor = Evetac(EvetacConfig(window_ms=5.0))
    assert sensor.name == "evetac" and sensor.rate_hz == 200.0 and sensor.frame_shape == (120, 160)
    with pytest.raises(ValueError):
        EvetacConfig(sensor_width_px=650)


def test_realtime_playback_keeps_the_recordings_pace(tmp_path):
    path = tmp_path / "short.aedat4"
    t = np.arange(0, 300_000, 500)
    write_event_recording(path, BASE_US + t, t % 640, t % 480, t % 2 == 0)
    started = time.monotonic()
    log = _play(EvetacConfig(source=str(path), realtime=True), clock=time.monotonic)
    assert len(log["evetac"]) == 30
    assert time.monotonic() - started >= 0.28
    # Stamped on the cell clock: each frame leaves at (about) the time it is stamped with.
    assert log["evetac"][-1][0] == pytest.approx(started + 0.3, abs=0.2)


class _FakeCamera:
    """A dv camera stand-in that hands out real dv.EventStore batches, then nothing."""

    def __init__(self, batches):
        self.batches, self.running = list(batches), True

    def getEventResolution(self):
        return (640, 480)

    def getNextEventBatch(self):
        return self.batches.pop(0) if self.batches else None

    def isRunning(self):
        return self.running


def _fake_dv(monkeypatch, camera, names=("DXA0001", "DXA0002")):
    from types import SimpleNamespace

    import tactilab.robot.drivers.evetac as driver

    descriptors = [SimpleNamespace(cameraModel="DVXplorer", serialNumber=n) for n in names]
    opened = []
    fake = SimpleNamespace(
        io=SimpleNamespace(camera=SimpleNamespace(discover=lambda: descriptors, open=lambda d: opened.append(d) or camera)),
        noise=dv.noise,
    )
    monkeypatch.setattr(driver, "_dv", lambda: fake)
    return opened


def test_live_camera_path_with_a_stand_in_camera(monkeypatch):
    """Device path without hardware: camera choice by name, quiet windows closed on the clock, a lost camera."""
    store = dv.EventStore()
    for t in range(0, 25_000, 1_000):
        store.push_back(BASE_US + t, 8, 4, True)
    camera = _FakeCamera([store])
    opened = _fake_dv(monkeypatch, camera)
    assert discover_evetac() == ["DVXplorer_DXA0001", "DVXplorer_DXA0002"]
    assert evetac_status(EvetacConfig(camera_name="0002")) == (True, "Evetac: camera DVXplorer_DXA0002")
    with pytest.raises(DeviceUnavailable) as caught:
        Evetac(EvetacConfig(camera_name="XYZ")).start()
    _assert_one_line(caught.value, "'XYZ'", "DVXplorer_DXA0001")

    now = [50.0]
    sensor = Evetac(EvetacConfig(camera_name="0002"), clock=lambda: now[0])
    log = []
    sensor.set_sink(lambda stream, t_s, payload: log.append((stream, t_s, payload)))
    sensor.start()
    assert opened[-1].serialNumber == "DXA0002"
    assert sensor.wait_frames(2, timeout_s=2.0)  # the batch reaches window 2: windows 0 and 1 close
    now[0] = 50.105  # 10.5 windows later, no events: all but the last 2 windows close on the clock
    assert sensor.wait_frames(8, timeout_s=2.0)
    time.sleep(0.05)
    assert sensor.frames == 8
    frames = [p for s, _, p in log if s == "evetac"]
    assert [f.t_s for f in frames] == pytest.approx([50.0 + 0.01 * (k + 1) for k in range(8)])
    assert frames[0].data[1, 2] == 255 and np.count_nonzero(frames[0].data != 127) == 1
    assert all(np.all(f.data == 127) for f in frames[3:])
    camera.running = False
    deadline = time.monotonic() + 2.0
    while sensor.running and time.monotonic() < deadline:
        time.sleep(0.005)
    assert sensor.error is not None and "the camera stopped streaming" in sensor.error
    sensor.stop()
