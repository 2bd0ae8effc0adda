"""Episode store: round trip, recording a simulated cell, SIGKILL crash safety, errors, discard.

Real zarr on ``tmp_path`` and a real child process for the crash test.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from tactilab.policy.episodes import reader as episode_reader
from tactilab.policy.episodes import zarr_layout as episode_zarr
from tactilab.policy.episodes.format import EVENT_STREAM, IMAGE_STREAMS, default_stream_specs
from tactilab.policy.episodes.writer import EpisodeError, EpisodeReader, EpisodeWriteError, EpisodeWriter, recover_episode
from tactilab.robot.interfaces import RobotMode, RobotState, SensorFrame
from tactilab.robot.sim.cell import MatchPose, SimCellConfig, SimWorkCell

HELPER = Path(__file__).parent / "helpers" / "record_episode_child.py"
SMALL_SHAPES = {"gelsight": (12, 16, 3), "evetac": (12, 16), "realsense": (24, 32, 3)}
RATES = {"gelsight": 18.0, "evetac": 100.0, "realsense": 30.0}
EVENT_DTYPE = np.dtype([("t", "<f8"), ("x", "<u2"), ("y", "<u2"), ("p", "i1")])


def small_specs():
    return default_stream_specs(
        gelsight_shape=SMALL_SHAPES["gelsight"],
        evetac_shape=SMALL_SHAPES["evetac"],
        realsense_shape=SMALL_SHAPES["realsense"],
    )


def robot_state(i: int) -> RobotState:
    q = i + 0.01 * np.arange(7)
    return RobotState(
        t_s=(i + 1) / 600.0,
        q_rad=q,
        dq_rad_per_s=-q,
        ee_pose=q + 100.0,
        external_wrench=np.full(6, 0.5 * i),
        target_pose=2.0 * q,
        mode=RobotMode.IMPEDANCE,
    )


def frame_data(stream: str, index: int) -> np.ndarray:
    shape = SMALL_SHAPES[stream]
    return ((np.arange(int(np.prod(shape))) + 7 * index) % 251).astype(np.uint8).reshape(shape)


def synthetic_samples(duration_s: float = 2.5, seed: int = 0):
    """Every sample of a synthetic episode, in time order: (stream, t, payload)."""
    rng = np.random.default_rng(seed)
    samples = []
    for i in range(int(duration_s * 600)):
        samples.append(("proprio", (i + 1) / 600.0, robot_state(i)))
    for stream, rate in RATES.items():
        for k in range(int(duration_s * rate) + 1):
            samples.append((stream, k / rate, SensorFrame(k / rate, k, frame_data(stream, k))))
    for k in range(int(duration_s * 100) + 1):
        t_end = k / 100.0
        n = int(rng.integers(0, 60))
        events = np.empty(n, EVENT_DTYPE)
        events["t"] = np.sort(t_end - rng.uniform(0.0, 0.01, n))
        events["x"] = rng.integers(0, 160, n)
        events["y"] = rng.integers(0, 120, n)
        events["p"] = rng.choice(np.array([-1, 1], np.int8), n)
        samples.append((EVENT_STREAM, t_end, events))
    # Interleave the streams by time, as a cell publishes them (stable: events before their frame).
    samples.sort(key=lambda s: s[1])
    return samples


def check_synthetic(reader: EpisodeReader, samples) -> None:
    n_proprio = sum(1 for s in samples if s[0] == "proprio")
    events = np.concatenate([s[2] for s in samples if s[0] == EVENT_STREAM])
    expected_counts = {"proprio": n_proprio, EVENT_STREAM: len(events)}
    for stream in IMAGE_STREAMS:
        expected_counts[stream] = sum(1 for s in samples if s[0] == stream)
    assert reader.frame_counts == expected_counts
    assert reader.attrs["frame_counts"] == expected_counts

    i = np.arange(n_proprio)
    q = i[:, None] + 0.01 * np.arange(7)[None, :]
    np.testing.assert_array_equal(reader.timestamps("proprio"), (i + 1) / 600.0)
    np.testing.assert_array_equal(reader.read("proprio", "q"), q)
    np.testing.assert_array_equal(reader.read("proprio", "dq"), -q)
    np.testing.assert_array_equal(reader.read("proprio", "ee_pose"), q + 100.0)
    np.testing.assert_array_equal(reader.read("proprio", "wrench"), np.repeat(0.5 * i[:, None], 6, axis=1))
    np.testing.assert_array_equal(reader.read("proprio", "target_pose"), 2.0 * q)
    for stream in IMAGE_STREAMS:
        n = expected_counts[stream]
        frames = reader.read(stream, "frames")
        assert frames.shape == (n, *SMALL_SHAPES[stream]) and frames.dtype == np.uint8
        for k in range(n):
            np.testing.assert_array_equal(frames[k], frame_data(stream, k))
        np.testing.assert_array_equal(reader.timestamps(stream), np.arange(n) / RATES[stream])
    for field in ("t", "x", "y", "p"):
        got = reader.read(EVENT_STREAM, field)
        np.testing.assert_array_equal(got, events[field])
        assert got.dtype == events.dtype[field]
    for stream in reader.streams():
        t = reader.timestamps(stream)
        assert np.all(np.isfinite(t)) and np.all(np.diff(t) >= 0)


@pytest.mark.parametrize("flush_every_s, zarr_path", [(1.0, False), (0.25, False), (0.25, True)])
def test_round_trip_synthetic(tmp_path, monkeypatch, flush_every_s, zarr_path):
    if zarr_path:  # zarr's own write path (used when the array layout is not the expected one)
        monkeypatch.setattr(episode_zarr.ChunkWriter, "supports", staticmethod(lambda *a: False))
    samples = synthetic_samples()
    path = tmp_path / "episodes" / "demo_0001.zarr"
    writer = EpisodeWriter(path, small_specs(), {"seed": 7, "pose": {"coverage_mm": 14.0}}, flush_every_s=flush_every_s)
    assert bool(writer._chunk_writers) != zarr_path
    half = len(samples) // 2
    for stream, t, payload in samples[:half]:
        writer.append(stream, t, payload)
    writer.flush()
    live = EpisodeReader(path)  # a reader while recording sees exactly what was flushed
    assert live.status == "recording"
    assert live.frame_counts == writer.frame_counts == writer.committed_counts
    for stream, t, payload in samples[half:]:
        writer.append(stream, t, payload)
    counts = writer.close()
    assert counts == writer.frame_counts
    assert writer.bytes_on_disk() > 0

    reader = EpisodeReader(path)
    assert reader.status == "complete"
    assert reader.attrs["seed"] == 7 and reader.attrs["pose"] == {"coverage_mm": 14.0}
    assert reader.attrs["rates_hz"]["gelsight"] == 18.0
    check_synthetic(reader, samples)
    assert not list(path.rglob("*.partial"))


@pytest.mark.parametrize("run_bytes", [64 * 1024 * 1024, 1])  # 1: every chunk read on its own
def test_read_selections(tmp_path, monkeypatch, run_bytes):
    monkeypatch.setattr(episode_reader, "_READ_RUN_BYTES", run_bytes)
    samples = synthetic_samples(duration_s=2.2)
    path = tmp_path / "sel.zarr"
    with EpisodeWriter(path, small_specs(), {}) as writer:
        for sample in samples:
            writer.append(*sample)
    reader = EpisodeReader(path)
    frames = reader.read("realsense", "frames")
    q = reader.read("proprio", "q")
    n = len(frames)
    for sl in (slice(5, 40, 3), slice(None, None, -2), slice(-10, None), slice(28, 32), slice(50, 40)):
        np.testing.assert_array_equal(reader.read("realsense", "frames", sl), frames[sl])
    spread = np.array([0, 1, 29, 30, 31, 45, 59, 60, n - 1])
    for idx in (np.array([0, 1, 29, 30, 31, n - 1]), spread, np.arange(10, 20), np.array([5], np.int32)):
        np.testing.assert_array_equal(reader.read("realsense", "frames", idx), frames[idx])
    unsorted = np.array([45, 3, 3, 30, 0])
    np.testing.assert_array_equal(reader.read("realsense", "frames", unsorted), frames[unsorted])
    np.testing.assert_array_equal(reader.read("proprio", "q", np.array([0, 599, 600, 1200])), q[[0, 599, 600, 1200]])
    assert reader.read("proprio", "q", np.array([], np.int64)).shape == (0, 7)
    with pytest.raises(IndexError):
        reader.read("realsense", "frames", np.array([0, n]))
    with pytest.raises(KeyError, match="nosuch"):
        reader.read("nosuch", "frames")
    with pytest.raises(KeyError, match="nofield"):
        reader.read("proprio", "nofield")


def test_record_sim_cell(tmp_path):
    cell = SimWorkCell(SimCellConfig(), MatchPose(14.0, 10.0), seed=1)
    path = tmp_path / "sim.zarr"
    writer = EpisodeWriter(path, default_stream_specs(), {"seed": 1})
    produced: dict[str, list] = {}

    def keep(stream, t, payload):
        if stream == "proprio":
            produced.setdefault(stream, []).append((t, payload.q_rad.copy()))
        elif stream == EVENT_STREAM:
            produced.setdefault(stream, []).append(payload.copy())
        else:
            produced.setdefault(stream, []).append((t, payload.index, payload.data.copy()))

    cell.subscribe(writer.append)
    cell.subscribe(keep)
    cell.run(1.5)
    writer.close()

    reader = EpisodeReader(path)
    counts = reader.frame_counts
    assert abs(counts["proprio"] - 600 * 1.5) <= 2
    assert abs(counts["gelsight"] - (18 * 1.5 + 1)) <= 1
    assert abs(counts["evetac"] - (100 * 1.5 + 1)) <= 1
    assert abs(counts["realsense"] - (30 * 1.5 + 1)) <= 1
    assert counts["proprio"] == len(produced["proprio"])
    np.testing.assert_array_equal(reader.timestamps("proprio"), [t for t, _ in produced["proprio"]])
    np.testing.assert_array_equal(reader.read("proprio", "q"), np.stack([q for _, q in produced["proprio"]]))
    for stream in IMAGE_STREAMS:
        got = produced[stream]
        assert counts[stream] == len(got)
        assert [k for _, k, _ in got] == list(range(len(got)))
        assert reader.timestamps(stream)[0] == 0.0  # frame 0 at t = 0
        np.testing.assert_array_equal(reader.timestamps(stream), [t for t, _, _ in got])
        np.testing.assert_array_equal(reader.read(stream, "frames"), np.stack([d for _, _, d in got]))
    events = np.concatenate(produced[EVENT_STREAM])
    assert counts[EVENT_STREAM] == len(events)
    for field in ("t", "x", "y", "p"):
        np.testing.assert_array_equal(reader.read(EVENT_STREAM, field), events[field])


def _read_lines(stream, out: list, ready: threading.Event, threshold_s: float):
    for line in stream:
        out.append(line.strip())
        if line.startswith("t=") and float(line[2:]) >= threshold_s:
            ready.set()
    ready.set()


def test_sigkill_leaves_a_readable_episode(tmp_path):
    path = tmp_path / "killed.zarr"
    child = subprocess.Popen(
        [sys.executable, str(HELPER), str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        bufsize=1,
    )
    lines: list[str] = []
    ready = threading.Event()
    reader_thread = threading.Thread(target=_read_lines, args=(child.stdout, lines, ready, 3.0), daemon=True)
    reader_thread.start()
    try:
        assert ready.wait(90.0), "the child never reported 3 s of simulated time"
        reported = [float(line[2:]) for line in lines if line.startswith("t=")]
        assert reported and reported[-1] >= 3.0, (lines, child.stderr.read() if child.poll() is not None else "")
        os.kill(child.pid, signal.SIGKILL)
        reported_s = reported[-1]
    finally:
        if child.poll() is None:
            child.kill()
        child.wait(30)
    assert child.returncode == -signal.SIGKILL

    reader = EpisodeReader(path)
    assert reader.status == "recording"
    before = reader.frame_counts
    counts = recover_episode(path)
    assert counts == before
    assert recover_episode(path) == counts  # idempotent
    recovered = EpisodeReader(path)
    assert recovered.status == "incomplete"
    assert recovered.frame_counts == counts == recovered.attrs["frame_counts"]
    assert not list(path.rglob("*.partial"))
    for stream in recovered.streams():
        n = counts[stream]
        assert n > 0, stream
        t = recovered.timestamps(stream)
        assert len(t) == n and np.all(np.isfinite(t))
        assert np.all(np.diff(t) > 0) if stream != EVENT_STREAM else np.all(np.diff(t) >= 0)
        assert t[-1] >= reported_s - 1.2, (stream, t[-1], reported_s)
        for field in recovered.fields(stream):
            data = recovered.read(stream, field)
            assert len(data) == n, (stream, field)
            if data.dtype.kind == "f":
                assert np.all(np.isfinite(data)), (stream, field)
    # The cell's clock: proprio on 1 ms ticks, frames on their rate's grid from t = 0.
    t = recovered.timestamps("proprio")
    np.testing.assert_allclose(t * 1000.0, np.round(t * 1000.0), atol=1e-6)
    for stream, rate in RATES.items():
        t = recovered.timestamps(stream)
        np.testing.assert_allclose(t, np.arange(len(t)) / rate, atol=1.5e-3)
        assert recovered.read(stream, "frames", np.array([len(t) - 1])).any()  # last frame is real, not fill


def test_reader_trusts_only_committed_and_finite(tmp_path):
    """An array longer than its data (length published, chunk never written) reads only the data."""
    path = tmp_path / "torn.zarr"
    writer = EpisodeWriter(path, small_specs(), {})
    for sample in synthetic_samples(duration_s=1.2):
        writer.append(*sample)
    writer.flush()
    written = writer.committed_counts["proprio"]
    # Simulate a publish that ran ahead of its data: committed length beyond what was written.
    group_json = path / "proprio" / "zarr.json"
    doc = json.loads(group_json.read_text())
    doc["attributes"]["committed_length"] = written + 700
    group_json.write_text(json.dumps(doc))
    (path / "proprio" / "q" / "zarr.json.1234.partial").write_text("{half")
    writer._stop_thread()  # the process "dies": nothing else is written

    reader = EpisodeReader(path)
    assert reader.status == "recording"
    assert reader.frame_counts["proprio"] == written
    assert np.all(np.isfinite(reader.read("proprio", "q")))
    counts = recover_episode(path)
    assert counts["proprio"] == written
    assert not list(path.rglob("*.partial"))
    recovered = EpisodeReader(path)
    assert recovered.status == "incomplete"
    assert recovered.read("proprio", "q").shape == (written, 7)


def test_wrong_frame_shape_raises_at_once(tmp_path):
    writer = EpisodeWriter(tmp_path / "shape.zarr", small_specs(), {})
    with pytest.raises(ValueError, match="realsense"):
        writer.append("realsense", 0.0, SensorFrame(0.0, 0, np.zeros((5, 5, 3), np.uint8)))
    with pytest.raises(ValueError, match="proprio"):
        writer.append("proprio", 0.1, robot_state(0))
        writer.append("proprio", 0.05, robot_state(1))  # time going back
    writer.close()


def test_writer_thread_failure_surfaces(tmp_path, monkeypatch):
    path = tmp_path / "fail.zarr"
    writer = EpisodeWriter(path, small_specs(), {})
    original_put = episode_zarr.ChunkWriter._put

    def disk_full(self, ci, block):
        if "proprio" in str(self._dir):
            raise OSError(28, "No space left on device")
        original_put(self, ci, block)

    monkeypatch.setattr(episode_zarr.ChunkWriter, "_put", disk_full)
    for i in range(10):
        writer.append("proprio", (i + 1) / 600.0, robot_state(i))
    for k in range(3):
        writer.append("gelsight", k / 18.0, SensorFrame(k / 18.0, k, frame_data("gelsight", k)))
    with pytest.raises(EpisodeWriteError, match="proprio.*No space left"):
        writer.flush()  # the write on the writer thread fails; the caller hears of it here
    with pytest.raises(EpisodeWriteError, match="proprio"):
        writer.append("gelsight", 0.5, SensorFrame(0.5, 3, frame_data("gelsight", 3)))
    with pytest.raises(EpisodeWriteError, match="proprio"):
        writer.close()
    reader = EpisodeReader(path)
    assert reader.status == "incomplete"  # close recovered what was on disk
    assert reader.frame_counts["proprio"] == 0


def test_wrong_robot_state_shape_surfaces_on_next_call(tmp_path):
    """RobotStates are stacked on the writer thread: a bad one fails there, and the next call says so."""
    path = tmp_path / "rs.zarr"
    writer = EpisodeWriter(path, small_specs(), {})
    bad = robot_state(4)
    bad = RobotState(bad.t_s, np.zeros(6), bad.dq_rad_per_s, bad.ee_pose, bad.external_wrench, bad.target_pose, bad.mode)
    for i in range(600):  # one chunk: handed to the writer thread at the chunk boundary
        writer.append("proprio", (i + 1) / 600.0, robot_state(i) if i != 4 else bad)
    writer._queue.join()  # wait until the writer thread has tried it
    with pytest.raises(EpisodeWriteError, match="proprio"):
        writer.append("proprio", 1.5, robot_state(600))
    with pytest.raises(EpisodeWriteError, match="proprio"):
        writer.close()
    assert EpisodeReader(path).frame_counts["proprio"] == 0


def test_disk_failure_surfaces_on_next_call(tmp_path):
    path = tmp_path / "disk.zarr"
    writer = EpisodeWriter(path, small_specs(), {})
    (path / "gelsight" / "frames" / "c").write_text("not a directory")  # chunk folder cannot be made
    for k in range(18):  # one chunk: handed to the writer thread at the chunk boundary
        writer.append("gelsight", k / 18.0, SensorFrame(k / 18.0, k, frame_data("gelsight", k)))
    with pytest.raises(EpisodeWriteError, match="gelsight"):
        writer.flush()
    with pytest.raises(EpisodeWriteError, match="gelsight"):
        writer.append("gelsight", 2.0, SensorFrame(2.0, 18, frame_data("gelsight", 18)))
    with pytest.raises(EpisodeWriteError):
        writer.close()


def test_missing_or_corrupt_episode(tmp_path):
    with pytest.raises(EpisodeError, match="nothing_here"):
        EpisodeReader(tmp_path / "nothing_here.zarr")
    with pytest.raises(EpisodeError, match="nothing_here"):
        recover_episode(tmp_path / "nothing_here.zarr")
    bad = tmp_path / "bad.zarr"
    bad.mkdir()
    (bad / "zarr.json").write_text("{not json")
    with pytest.raises(EpisodeError, match="bad.zarr"):
        EpisodeReader(bad)
    path = tmp_path / "exists.zarr"
    EpisodeWriter(path, small_specs(), {}).close()
    with pytest.raises(EpisodeError, match="exists"):
        EpisodeWriter(path, small_specs(), {})
    with pytest.raises(ValueError, match="reserved"):
        EpisodeWriter(tmp_path / "attrs.zarr", small_specs(), {"status": "x"})


def test_discard_removes_the_episode(tmp_path):
    path = tmp_path / "datasets" / "d" / "episodes" / "demo.zarr"
    writer = EpisodeWriter(path, small_specs(), {})
    for sample in synthetic_samples(duration_s=1.2):
        writer.append(*sample)
    assert path.is_dir()
    writer.discard()
    assert not path.exists()
    assert writer.bytes_on_disk() == 0
    assert not list(path.parent.iterdir())  # no temporary folders left either
    with pytest.raises(EpisodeError):
        writer.append("proprio", 5.0, robot_state(0))


def test_recover_refuses_a_live_recording(tmp_path):
    path = tmp_path / "live.zarr"
    writer = EpisodeWriter(path, small_specs(), {})
    for sample in synthetic_samples(duration_s=1.2):
        writer.append(*sample)
    writer.flush()
    with pytest.raises(EpisodeError, match="still being recorded"):
        recover_episode(path)
    assert EpisodeReader(path).status == "recording"
    writer.close()
    assert recover_episode(path) == EpisodeReader(path).frame_counts  # complete: nothing to do
    assert EpisodeReader(path).status == "complete"
