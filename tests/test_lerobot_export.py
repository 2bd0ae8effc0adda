"""LeRobot v3.0 export on a real SQLite file and real recorded sim demos, read back with pyarrow and PyAV."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import av
import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from sqlalchemy import select

from tactilab.backend.demos.catalog import get_or_create_dataset, list_demos
from tactilab.backend.demos.collection import collect
from tactilab.backend.export.lerobot import ALIGN_STREAMS, CAMERA_MODES, IMAGE_FEATURES, TASK, ExportError, export_lerobot
from tactilab.backend.storage.db import default_database_url, init_db
from tactilab.backend.storage.models import DemoRow
from tactilab.policy.data.downsample import align_episode
from tactilab.policy.episodes.writer import EpisodeReader
from tactilab.policy.runtime.normalize import canonicalize_quaternion

FPS = 30
VIDEO_KEYS = [k for k, storage in CAMERA_MODES["video"].items() if storage == "video"]
PNG_KEYS = [k for k in IMAGE_FEATURES if k not in VIDEO_KEYS]


# ------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """The tiny plan (3 demos) recorded into a fresh data folder."""
    data_dir = tmp_path_factory.mktemp("lerobot") / "data"
    data_dir.mkdir()
    sessions = init_db(default_database_url(data_dir))
    summary = collect(data_dir, sessions, "tiny", "tiny", workers=2)
    assert summary["recorded"] == 3
    return data_dir, sessions


@pytest.fixture(scope="module")
def exported(recorded, tmp_path_factory):
    data_dir, sessions = recorded
    out = tmp_path_factory.mktemp("export") / "tiny_lerobot"
    calls = []
    summary = export_lerobot(data_dir, sessions, "tiny", out, fps=FPS, progress=lambda *a: calls.append(a))
    return out, summary, calls


# ------------------------------------------------------------------ helpers
def read_data(root: Path) -> pa.Table:
    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    assert files, "no data parquet written"
    return pa.concat_tables([pq.read_table(f) for f in files])


def column(table: pa.Table, name: str) -> np.ndarray:
    col = table.column(name).combine_chunks()
    if pa.types.is_fixed_size_list(col.type):
        return col.flatten().to_numpy().reshape(len(col), col.type.list_size)
    return col.to_numpy()


def decode_png(data: bytes) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    return np.ascontiguousarray(bgr[..., ::-1])


def align(reader):
    return align_episode(reader, ALIGN_STREAMS, FPS, repeat_slower_streams=True)


def decode_video(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Every frame of an MP4 (RGB) and its presentation time (s), with PyAV."""
    with av.open(str(path)) as container:
        frames = [(f.to_ndarray(format="rgb24"), float(f.pts * f.time_base)) for f in container.decode(video=0)]
    return np.stack([f for f, _ in frames]), np.array([t for _, t in frames])


def episodes_by_demo(recorded) -> dict[int, EpisodeReader]:
    data_dir, sessions = recorded
    return {d.id: EpisodeReader(data_dir / d.episode_path) for d in list_demos(sessions, "tiny")}


def cli_command() -> list[str]:
    """``tactilab dataset export-lerobot`` through the main CLI."""
    return [sys.executable, "-m", "tactilab.app.cli", "dataset", "export-lerobot"]


# ------------------------------------------------------------------ tests
def test_layout_counts_and_keys_agree(exported):
    out, summary, calls = exported
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == FPS == summary["fps"]
    assert info["total_episodes"] == 3 == summary["episodes"] and info["total_tasks"] == 1
    assert info["splits"] == {"train": "0:3"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    lerobot_keys = {
        "codebase_version",
        "robot_type",
        "total_episodes",
        "total_frames",
        "total_tasks",
        "chunks_size",
        "data_files_size_in_mb",
        "video_files_size_in_mb",
        "fps",
        "splits",
        "data_path",
        "video_path",
        "features",
    }
    assert set(info) == lerobot_keys  # nothing of our own (no image_path)
    assert (out / info["data_path"].format(chunk_index=0, file_index=0)).is_file()
    for name in ("meta/stats.json", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet"):
        assert (out / name).is_file(), name
    assert not (out / "images").exists()  # every image is stored once

    data = read_data(out)
    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet")
    lengths = column(episodes, "length")
    assert info["total_frames"] == data.num_rows == int(lengths.sum()) == summary["frames"]
    assert column(episodes, "dataset_to_index")[-1] == data.num_rows

    features = info["features"]
    assert data.column_names == [k for k, ft in features.items() if ft["dtype"] != "video"]
    assert {
        "observation.state",
        "action",
        "observation.wrench",
        "observation.joint_positions",
        "observation.joint_velocities",
        *IMAGE_FEATURES,
    } <= set(features)
    assert {"timestamp", "frame_index", "episode_index", "index", "task_index"} <= set(features)
    assert features["observation.state"]["names"] == ["x", "y", "z", "qx", "qy", "qz", "qw"]
    assert features["observation.wrench"]["shape"] == [6] and features["observation.joint_positions"]["shape"] == [7]
    assert features["observation.images.gelsight"]["shape"] == [120, 160, 3]
    assert features["observation.images.evetac"]["shape"] == [120, 160, 3]
    assert features["observation.images.realsense"]["shape"] == [240, 320, 3]
    for key in VIDEO_KEYS:
        ft = features[key]
        assert ft["dtype"] == "video" and ft["names"] == ["height", "width", "channels"]
        assert ft["info"] == {
            "video.height": ft["shape"][0],
            "video.width": ft["shape"][1],
            "video.codec": "av1",
            "video.pix_fmt": "yuv420p",
            "video.is_depth_map": False,
            "video.fps": FPS,
            "video.channels": 3,
            "has_audio": False,
        }
        assert (out / info["video_path"].format(video_key=key, chunk_index=0, file_index=0)).is_file()
    for key, ft in features.items():
        if ft["dtype"] == "video":
            continue
        field = data.schema.field(key)
        if ft["dtype"] == "image":
            assert ft["names"] == ["height", "width", "channels"]
            assert field.type == pa.struct([("bytes", pa.binary()), ("path", pa.string())])
        elif ft["shape"] == [1]:
            assert field.type == pa.from_numpy_dtype(np.dtype(ft["dtype"])), key
        else:
            assert field.type.list_size == ft["shape"][0] and field.type.value_type == pa.from_numpy_dtype(
                np.dtype(ft["dtype"])
            ), key

    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert tasks.column("task").to_pylist() == [TASK] and tasks.column("task_index").to_pylist() == [0]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    assert calls[0] == (0, 3, None) and [c[0] for c in calls] == [0, 1, 2, 3]
    assert calls[-1][2]["frames"] == lengths[-1]
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")], "temporary folder left behind"


def test_lengths_and_indices_follow_the_alignment(exported, recorded):
    out, _, _ = exported
    readers = episodes_by_demo(recorded)
    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet")
    data = read_data(out)
    frame_index, index = column(data, "frame_index"), column(data, "index")
    episode_index, timestamp = column(data, "episode_index"), column(data, "timestamp")
    assert np.array_equal(index, np.arange(data.num_rows))  # global, in order
    assert column(episodes, "demo_id").tolist() == sorted(readers)  # demo id order
    start = 0
    for row in episodes.to_pylist():
        alignment = align(readers[row["demo_id"]])
        length = row["length"]
        assert length == len(alignment) > 90
        assert (row["dataset_from_index"], row["dataset_to_index"]) == (start, start + length)
        assert row["tasks"] == [TASK] and (row["data/chunk_index"], row["data/file_index"]) == (0, 0)
        assert row["t_first_frame_s"] == pytest.approx(alignment.tick_times_s[0])
        for key in VIDEO_KEYS:  # episodes back to back in one video file per camera
            assert row[f"videos/{key}/from_timestamp"] == pytest.approx(start / FPS)
            assert row[f"videos/{key}/to_timestamp"] == pytest.approx((start + length) / FPS)
        rows = slice(start, start + length)
        assert np.array_equal(frame_index[rows], np.arange(length))  # restarts per episode
        assert np.all(episode_index[rows] == row["episode_index"])
        assert np.allclose(timestamp[rows], np.arange(length) / FPS, atol=1e-5)
        start += length
    assert np.all(column(data, "task_index") == 0)


def test_quaternions_share_one_hemisphere_and_stay_continuous(exported):
    out, _, _ = exported
    data = read_data(out)
    reference = np.asarray(json.loads((out / "meta/tactilab_export.json").read_text())["quat_reference"])
    state, action = column(data, "observation.state")[:, 3:], column(data, "action")[:, 3:]
    episode = column(data, "episode_index")
    assert np.all(state @ reference >= 0) and np.all(action @ reference >= 0)
    assert np.all(np.sum(state * action, axis=1) > 0)  # never opposite hemispheres
    same_episode = episode[1:] == episode[:-1]
    assert np.all(np.sum(state[1:] * state[:-1], axis=1)[same_episode] > 0.9)  # no sign jump between frames


def test_values_equal_what_the_episode_store_and_alignment_give(exported, recorded):
    out, _, _ = exported
    readers = episodes_by_demo(recorded)
    info = json.loads((out / "meta/info.json").read_text())
    reference = json.loads((out / "meta/tactilab_export.json").read_text())["quat_reference"]
    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    data = read_data(out)
    state, action, wrench = column(data, "observation.state"), column(data, "action"), column(data, "observation.wrench")
    videos = {
        key: decode_video(out / info["video_path"].format(video_key=key, chunk_index=0, file_index=0)) for key in VIDEO_KEYS
    }
    for row in (episodes[0], episodes[2]):
        reader = readers[row["demo_id"]]
        alignment = align(reader)
        ip = alignment.indices["proprio"]
        rows = slice(row["dataset_from_index"], row["dataset_to_index"])
        ee = canonicalize_quaternion(reader.read("proprio", "ee_pose", ip), reference)
        assert np.array_equal(state[rows], ee.astype(np.float32))
        assert np.array_equal(wrench[rows], reader.read("proprio", "wrench", ip).astype(np.float32))
        assert np.array_equal(
            column(data, "observation.joint_positions")[rows], reader.read("proprio", "q", ip).astype(np.float32)
        )
        assert np.array_equal(
            column(data, "observation.joint_velocities")[rows], reader.read("proprio", "dq", ip).astype(np.float32)
        )
        # action: the pose of the next frame; the last one a pose reached one period later
        assert np.array_equal(action[rows][:-1], state[rows][1:])
        t_proprio = reader.timestamps("proprio")
        last = np.searchsorted(t_proprio, alignment.tick_times_s[-1] + 1.0 / FPS + 1e-6, side="right") - 1
        assert last >= ip[-1]
        last_pose = canonicalize_quaternion(reader.read("proprio", "ee_pose", np.array([last])), reference)[0]
        assert np.array_equal(action[rows][-1], last_pose.astype(np.float32))
        _check_camera_frames(reader, alignment, row, data.column, videos)


def _check_camera_frames(reader, alignment, row, data_column, videos):
    rows = slice(row["dataset_from_index"], row["dataset_to_index"])
    for key in PNG_KEYS:  # lossless: exactly the recorded frames
        images = data_column(key).combine_chunks()[rows]
        for j in (0, row["length"] // 2, row["length"] - 1):
            frame = reader.read(IMAGE_FEATURES[key], "frames", alignment.indices[IMAGE_FEATURES[key]][j : j + 1])[0]
            if frame.ndim == 2:  # Evetac: grayscale written as three equal channels
                frame = np.repeat(frame[..., None], 3, axis=-1)
            assert np.array_equal(decode_png(images[j].as_py()["bytes"]), frame), (key, j)
    for key in VIDEO_KEYS:  # lossy AV1: the frame at from_timestamp + j / fps is close to the recorded one
        frames, pts = videos[key]
        first = int(round(row[f"videos/{key}/from_timestamp"] * FPS))
        assert np.allclose(
            pts[first : first + row["length"]], row[f"videos/{key}/from_timestamp"] + np.arange(row["length"]) / FPS
        )
        recorded = reader.read(IMAGE_FEATURES[key], "frames", alignment.indices[IMAGE_FEATURES[key]])
        error = np.abs(frames[first : first + row["length"]].astype(np.int16) - recorded.astype(np.int16))
        assert error.mean() < 3.0, (key, error.mean())


def test_stats_are_consistent(exported):
    out, summary, _ = exported
    info = json.loads((out / "meta/info.json").read_text())
    stats = json.loads((out / "meta/stats.json").read_text())
    assert set(stats) == set(info["features"])
    data = read_data(out)
    for key, ft in info["features"].items():
        s = {k: np.asarray(v, dtype=np.float64) for k, v in stats[key].items()}
        assert {"min", "max", "mean", "std", "count", "q01", "q50", "q99"} <= set(s), key
        assert s["count"].tolist() == [summary["frames"]]
        assert np.all(s["min"] <= s["mean"] + 1e-9) and np.all(s["mean"] <= s["max"] + 1e-9), key
        assert np.all(s["min"] <= s["q50"]) and np.all(s["q50"] <= s["max"]) and np.all(s["std"] >= 0), key
        if ft["dtype"] in ("image", "video"):
            assert s["mean"].shape == (3, 1, 1) and np.all((s["min"] >= 0) & (s["max"] <= 1)), key
        else:
            values = column(data, key).reshape(data.num_rows, -1).astype(np.float64)
            assert s["min"].shape == (values.shape[1],)
            assert np.allclose(s["min"], values.min(axis=0)) and np.allclose(s["max"], values.max(axis=0)), key
            assert np.allclose(s["mean"], values.mean(axis=0), atol=1e-6), key
    # image statistics are those of the exported pixels, per channel, in [0, 1] units
    gel = np.stack([decode_png(v["bytes"]) for v in data.column("observation.images.evetac").to_pylist()])
    s = stats["observation.images.evetac"]
    assert np.allclose(np.asarray(s["mean"]).reshape(3), gel.reshape(-1, 3).mean(axis=0) / 255.0, atol=1e-9)
    assert np.allclose(np.asarray(s["std"]).reshape(3), gel.reshape(-1, 3).std(axis=0) / 255.0, atol=1e-9)
    evetac = np.asarray(stats["observation.images.evetac"]["mean"]).reshape(3)
    assert evetac[0] == pytest.approx(evetac[1]) == pytest.approx(evetac[2])
    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet")
    per_episode_counts = [c[0] for c in episodes.column("stats/observation.state/count").to_pylist()]
    assert per_episode_counts == column(episodes, "length").tolist()


def test_episode_labels_come_from_the_database(exported, recorded):
    out, _, _ = exported
    demos = {d.id: d for d in list_demos(recorded[1], "tiny")}
    rows = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    for row in rows:
        d = demos[row["demo_id"]]
        assert row["status"] == "complete" and row["outcome"] == d.outcome
        assert (row["coverage_class_mm"], row["angle_class_deg"]) == (d.coverage_class_mm, d.angle_class_deg)
        assert row["true_coverage_mm"] == pytest.approx(d.true_coverage_mm)
        assert row["true_angle_deg"] == pytest.approx(d.true_angle_deg)
        assert row["seed"] == d.seed and row["plan_key"] == d.plan_key
    provenance = json.loads((out / "meta/tactilab_export.json").read_text())
    assert provenance["source_dataset"] == "tiny" and [e["demo_id"] for e in provenance["episodes"]] == sorted(demos)


def test_incomplete_demos_only_on_request_and_data_files_roll_over(recorded, tmp_path):
    data_dir, sessions = recorded
    with sessions() as session, session.begin():
        row = session.scalar(select(DemoRow).order_by(DemoRow.id.desc()))
        last_id, row.status = row.id, "incomplete"
    (tmp_path / "two").mkdir()  # an existing empty folder is fine
    try:
        two = export_lerobot(data_dir, sessions, "tiny", tmp_path / "two", fps=10, cameras="image", action="target_pose")
        assert two["episodes"] == 2 and last_id not in two["demo_ids"] and two["skipped"] == []
        assert not (tmp_path / "two" / "videos").exists() and two["video_files"] == 0
        info_two = json.loads((tmp_path / "two/meta/info.json").read_text())
        assert info_two["video_path"] is None and info_two["fps"] == 10
        assert {ft["dtype"] for k, ft in info_two["features"].items() if k in IMAGE_FEATURES} == {"image"}
        first = pq.read_table(tmp_path / "two/meta/episodes/chunk-000/file-000.parquet").to_pylist()[0]
        reader = episodes_by_demo(recorded)[first["demo_id"]]
        alignment = align_episode(reader, ALIGN_STREAMS, 10)
        reference = json.loads((tmp_path / "two/meta/tactilab_export.json").read_text())["quat_reference"]
        target = canonicalize_quaternion(reader.read("proprio", "target_pose", alignment.indices["proprio"]), reference)
        two_data = read_data(tmp_path / "two")
        assert np.array_equal(column(two_data, "action")[: first["length"]], target.astype(np.float32))
        gel = reader.read("gelsight", "frames", alignment.indices["gelsight"][:1])[0]
        assert np.array_equal(decode_png(two_data.column("observation.images.gelsight")[0].as_py()["bytes"]), gel)
        # a tiny file size limit: one data file per episode, each episode pointing at its own
        three = export_lerobot(
            data_dir, sessions, "tiny", tmp_path / "three", fps=5, include_incomplete=True, data_files_size_in_mb=0.05
        )
    finally:
        with sessions() as session, session.begin():
            session.get(DemoRow, last_id).status = "complete"
    assert three["episodes"] == 3 and three["data_files"] == 3
    episodes = pq.read_table(tmp_path / "three/meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert episodes[-1]["status"] == "incomplete"
    info = json.loads((tmp_path / "three/meta/info.json").read_text())
    for row in episodes:
        path = (
            tmp_path / "three" / info["data_path"].format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
        )
        table = pq.read_table(path)
        assert column(table, "episode_index").tolist() == [row["episode_index"]] * row["length"]
        assert column(table, "index").tolist() == list(range(row["dataset_from_index"], row["dataset_to_index"]))


def test_bad_requests_are_refused_and_nothing_is_written(recorded, tmp_path):
    data_dir, sessions = recorded
    with pytest.raises(ExportError, match="no dataset named 'nope'"):
        export_lerobot(data_dir, sessions, "nope", tmp_path / "a")
    with sessions() as session, session.begin():
        get_or_create_dataset(session, "empty")
    with pytest.raises(ExportError, match="'empty' has no complete demos"):
        export_lerobot(data_dir, sessions, "empty", tmp_path / "a")
    with pytest.raises(ExportError, match="whole number"):
        export_lerobot(data_dir, sessions, "tiny", tmp_path / "a", fps=12.5)
    with pytest.raises(ExportError, match="at most 100"):
        export_lerobot(data_dir, sessions, "tiny", tmp_path / "a", fps=200)
    with pytest.raises(ExportError, match="cameras must be"):
        export_lerobot(data_dir, sessions, "tiny", tmp_path / "a", cameras="png")
    with pytest.raises(ExportError, match="vcodec must be"):
        export_lerobot(data_dir, sessions, "tiny", tmp_path / "a", vcodec="vp9")
    with pytest.raises(ExportError, match="action must be"):
        export_lerobot(data_dir, sessions, "tiny", tmp_path / "a", action="joints")
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_cli_exports_with_a_json_line_and_refuses_occupied_or_unknown(recorded, tmp_path):
    data_dir, _ = recorded
    base = cli_command()

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([*base, *args, "--data-dir", str(data_dir)], capture_output=True, text=True, timeout=180)

    done = run("tiny", str(tmp_path / "cli_out"), "--fps", "5", "--json", "--vcodec", "h264", "--cameras", "all-video")
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["episodes"] == 3 and summary["fps"] == 5 and summary["codebase_version"] == "v3.0"
    assert summary["video_files"] == 3 and summary["images"] == 0
    with av.open(str(tmp_path / "cli_out/videos/observation.images.evetac/chunk-000/file-000.mp4")) as container:
        assert container.streams.video[0].codec_context.name == "h264"
    assert json.loads((tmp_path / "cli_out/meta/info.json").read_text())["total_frames"] == summary["frames"]

    occupied = tmp_path / "occupied"
    occupied.mkdir()
    (occupied / "keep.txt").write_text("mine")
    refused = run("tiny", str(occupied), "--json")
    assert refused.returncode == 2
    assert "not empty" in refused.stderr and str(occupied) in refused.stderr
    assert [p.name for p in occupied.iterdir()] == ["keep.txt"] and (occupied / "keep.txt").read_text() == "mine"

    unknown = run("nope", str(tmp_path / "unknown_out"), "--json")
    assert unknown.returncode == 2 and "'nope'" in unknown.stderr
    assert not (tmp_path / "unknown_out").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cli_out", "occupied"]


def test_encoding_leaves_the_callers_scheduling_alone(tmp_path):
    # SVT-AV1 switches the thread opening an encoder to SCHED_FIFO 99 where it may (root): this suite's
    # main thread, and every browser and job it started afterwards, then starved the two cores.
    from tactilab.backend.export.lerobot_options import VIDEO_CODECS
    from tactilab.backend.export.lerobot_video import VideoTrack

    before = (os.sched_getscheduler(0), os.sched_getparam(0))
    for name in ("av1", "h264"):
        track = VideoTrack(tmp_path / name, "observation.images.wrist", 10, VIDEO_CODECS[name], (64, 48), 1000, 100.0)
        track.add_episode(np.zeros((3, 48, 64, 3), np.uint8))
        track.close()
        assert (tmp_path / name / track.files[0]).stat().st_size > 0
        assert (os.sched_getscheduler(0), os.sched_getparam(0)) == before, name
