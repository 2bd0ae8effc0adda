"""Recorder service, collection plans and dataset statistics on a real SQLite file and real episodes."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import func, select

from tactilab.backend.demos.catalog import UnknownPoseLabel, dataset_stats, list_demos
from tactilab.backend.demos.collection import collect, plan_items, thesis_counts, thesis_plan, tiny_plan
from tactilab.backend.demos.recorder import DemoRequest, NoRecording, Recorder, RecordingInProgress
from tactilab.backend.storage.db import default_database_url, init_db
from tactilab.backend.storage.models import DemoRow
from tactilab.policy.episodes.writer import EpisodeReader


@pytest.fixture()
def store(tmp_path):
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    return data_dir, init_db(default_database_url(data_dir))


def count_rows(sessions) -> int:
    with sessions() as session:
        return session.scalar(select(func.count()).select_from(DemoRow))


def test_record_one_demo_stores_row_and_readable_episode(store):
    data_dir, sessions = store
    summary = Recorder(data_dir, sessions, realtime=False).record(DemoRequest("ds", 14.0, 10.0, seed=3, note="first"))
    assert summary.status == "complete" and summary.outcome == "lit"
    assert summary.operator_note == "first" and summary.seed == 3
    assert abs(summary.true_angle_deg - 10.0) <= 5.0 and abs(summary.true_coverage_mm - 14.0) <= 6.0
    reader = EpisodeReader(data_dir / summary.episode_path)
    counts = reader.frame_counts
    assert counts == summary.frame_counts
    duration = summary.duration_s
    # Every stream at its own rate (frame 0 at t = 0 included).
    assert abs(counts["proprio"] - 600 * duration) <= 2
    assert abs(counts["gelsight"] - 18 * duration) <= 2
    assert abs(counts["evetac"] - 100 * duration) <= 2
    assert abs(counts["realsense"] - 30 * duration) <= 2
    assert reader.attrs["coverage_class_mm"] == 14.0


def test_second_recording_is_refused_then_stop_and_discard(store):
    data_dir, sessions = store
    recorder = Recorder(data_dir, sessions, realtime=True)
    demo_id = recorder.start(DemoRequest("ds", 7.0, -20.0, seed=1))
    with pytest.raises(RecordingInProgress, match=f"demo {demo_id}"):
        recorder.start(DemoRequest("ds", 7.0, 0.0, seed=2))
    stopped = recorder.stop()
    assert stopped.status == "complete" and stopped.duration_s < 5.0
    assert recorder.active is None
    with pytest.raises(NoRecording):
        recorder.stop()

    recorder.start(DemoRequest("ds", 21.0, 30.0, seed=4))
    discarded = recorder.discard()
    assert discarded.status == "discarded"
    assert not (data_dir / discarded.episode_path).exists()
    assert [d.status for d in list_demos(sessions, "ds")] == ["complete", "discarded"]


def test_bad_input_is_refused_and_nothing_is_written(store):
    data_dir, sessions = store
    recorder = Recorder(data_dir, sessions, realtime=False)
    with pytest.raises(UnknownPoseLabel, match="coverage 15 mm"):
        recorder.start(DemoRequest("ds", 15.0, 10.0))
    with pytest.raises(UnknownPoseLabel, match="angle 45"):
        recorder.start(DemoRequest("ds", 14.0, 45.0))
    with pytest.raises(ValueError, match="dataset name"):
        recorder.start(DemoRequest("../evil", 14.0, 10.0))
    with pytest.raises(ValueError, match="unknown plan"):
        collect(data_dir, sessions, "ds", "huge")
    with pytest.raises(ValueError, match="workers"):
        collect(data_dir, sessions, "ds", "tiny", workers=0)
    assert count_rows(sessions) == 0
    assert not (data_dir / "datasets").exists()


def test_thesis_plan_matches_table_5_1():
    plan = thesis_plan()
    assert len(plan) == 108 == sum(thesis_counts().values())
    assert len({item.key for item in plan}) == 108 and len({item.seed for item in plan}) == 108
    assert sum(1 for item in plan if item.pose.angle_deg == -20.0 and item.pose.coverage_mm == 7.0) == 8
    assert sum(1 for item in plan if item.pose.angle_deg == 30.0 and item.pose.coverage_mm == 21.0) == 5
    # The data-scaling plan: Table 5.1 four times, the thesis plan first, every seed new.
    x4 = plan_items("thesis-x4")
    assert len(x4) == 432 and x4[:108] == plan
    assert len({item.key for item in x4}) == 432 and len({item.seed for item in x4}) == 432
    assert sum(1 for item in x4 if item.pose == plan[0].pose) == 4 * 8


def test_collect_tiny_then_resume_records_nothing_twice(store):
    data_dir, sessions = store
    summary = collect(data_dir, sessions, "tiny", "tiny", workers=2)
    assert summary["recorded"] == len(tiny_plan()) == 3
    with pytest.raises(ValueError, match="--resume"):
        collect(data_dir, sessions, "tiny", "tiny")
    again = collect(data_dir, sessions, "tiny", "tiny", resume=True)
    assert again["recorded"] == 0 and again["already_present"] == 3
    demos = list_demos(sessions, "tiny")
    assert sorted(d.plan_key for d in demos) == ["tiny:000", "tiny:001", "tiny:002"]
    stats = dataset_stats(sessions, "tiny")
    assert stats["complete"] == 3
    assert stats["counts_grid"]["14"]["-10"] == 2 and stats["counts_grid"]["21"]["20"] == 1
    assert stats["counts_grid"]["7"]["0"] == 0
    assert stats["duration_s"]["mean"] > 5.0
    for demo in demos:
        assert EpisodeReader(Path(data_dir) / demo.episode_path).status == "complete"
