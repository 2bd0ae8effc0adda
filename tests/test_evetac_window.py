"""The Evetac window: a policy observing at 10 Hz sees every event since its last observation, the
same merge in training (recorded frames) and in trials (a cell's live frames)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tactilab.policy.data.preprocess import DEFAULT_IMAGE_SPECS, ImageSpec
from tactilab.policy.data.sequence_dataset import SequenceConfig, SequenceDataset
from tactilab.policy.data.synthetic import ArrayEpisode
from tactilab.policy.model.presets import get_preset
from tactilab.policy.runtime.normalize import image_spec_from_dict
from tactilab.robot.evetac_frames import NEGATIVE, NO_EVENT, POSITIVE, merge_frames
from tactilab.robot.frame_window import FrameWindow, close_sources, observation_sources
from tactilab.robot.sim.cell import MatchPose, SimWorkCell


def test_merge_keeps_the_newest_event_of_each_pixel():
    frames = np.full((3, 2, 3), NO_EVENT, np.uint8)
    frames[0, 0, 0] = POSITIVE  # only the oldest frame: kept
    frames[0, 0, 1], frames[2, 0, 1] = POSITIVE, NEGATIVE  # the newest wins
    frames[1, 1, 2], frames[2, 1, 2] = NEGATIVE, POSITIVE
    merged = merge_frames(frames)
    expected = np.full((2, 3), NO_EVENT, np.uint8)
    expected[0, 0], expected[0, 1], expected[1, 2] = POSITIVE, NEGATIVE, POSITIVE
    np.testing.assert_array_equal(merged, expected)
    np.testing.assert_array_equal(merge_frames(frames[:1]), frames[0])
    with pytest.raises(ValueError, match="uint8"):
        merge_frames(frames.astype(np.int16))


def test_window_is_checked_and_travels_with_the_image_spec():
    spec = dataclasses.replace(DEFAULT_IMAGE_SPECS["evetac"], window_frames=10)
    assert image_spec_from_dict("evetac", spec.to_dict()).window_frames == 10
    legacy = {k: v for k, v in spec.to_dict().items() if k != "window_frames"}
    assert image_spec_from_dict("evetac", legacy).window_frames == 1  # exports before the field
    with pytest.raises(ValueError, match="evetac"):
        ImageSpec("gelsight", 3, (108, 144), window_frames=2)  # an RGB image has no "no event"
    for bad in (0, 51, 2.5):
        with pytest.raises(ValueError, match="window_frames"):
            dataclasses.replace(spec, window_frames=bad)
    assert get_preset("cpu").replace(evetac_window_frames=10).evetac_window_frames == 10
    with pytest.raises(ValueError, match="evetac_window_frames"):
        get_preset("cpu").replace(evetac_window_frames=0)


def _event_episode(duration_s: float = 1.0) -> tuple[ArrayEpisode, np.ndarray]:
    """Evetac frame k has one positive event at pixel (0, k): a window of N frames shows N events."""
    data = {}
    t = np.arange(int(duration_s * 600) + 1) / 600.0
    pose = np.zeros((len(t), 7))
    pose[:, 6] = 1.0
    data["proprio"] = {"t": t, "ee_pose": pose, "target_pose": pose}
    n = int(duration_s * 100) + 1
    frames = np.full((n, 120, 160), NO_EVENT, np.uint8)
    frames[np.arange(n), 0, np.arange(n) % 160] = POSITIVE
    data["evetac"] = {"t": np.arange(n) / 100.0, "frames": frames}
    return ArrayEpisode(data, {"coverage_class_mm": 14.0, "angle_class_deg": 0.0}), frames


def test_training_frames_merge_the_window_ending_at_each_tick():
    episode, frames = _event_episode()
    specs = dict(DEFAULT_IMAGE_SPECS)
    specs["evetac"] = dataclasses.replace(specs["evetac"], window_frames=10, out_hw=(120, 160))
    ds = SequenceDataset([episode], SequenceConfig(sensors=("evetac",), image_specs=specs), train=False)
    stored = ds.frames["evetac"][:, 0].numpy()  # (L, 120, 160)
    latest = np.asarray([round(t * 100) for t in ds.tick_times_s[0]])
    for row, k in zip(stored, latest):
        lit = set(np.flatnonzero(row[0] == POSITIVE))
        assert lit == set(range(max(0, k - 9), k + 1)), k  # the frames k-9 … k (fewer at the start)
        assert (row[1:] == NO_EVENT).all()
    single = SequenceDataset([episode], SequenceConfig(sensors=("evetac",)), train=False)
    assert len(single) == len(ds)


def test_a_cells_window_merges_its_latest_frames():
    cell = SimWorkCell(None, MatchPose(14.0, 0.0), seed=3)
    try:
        published: list[np.ndarray] = []
        cell.subscribe(lambda stream, _t, frame: published.append(frame.data) if stream == "evetac" else None)
        sources = observation_sources(cell, {"evetac": 10, "realsense": 1})
        assert isinstance(sources["evetac"], FrameWindow) and sources["realsense"] is cell.sensors["realsense"]
        for _ in range(int(0.25 / cell.dt_s)):
            cell.step()
        assert len(published) >= 20
        window = sources["evetac"].latest()
        np.testing.assert_array_equal(window.data, merge_frames(np.stack(published[-10:])))
        assert window.index == cell.sensors["evetac"].latest().index
        events = np.count_nonzero(window.data != NO_EVENT)
        assert events > np.count_nonzero(published[-1] != NO_EVENT)  # ten windows of shot noise at least
        close_sources(sources)
        for _ in range(int(0.05 / cell.dt_s)):
            cell.step()
        assert cell.sensors["evetac"].latest().index > window.index
        assert sources["evetac"].latest().index == window.index  # closed: it no longer follows the cell
    finally:
        cell.close()


def test_a_run_trained_before_the_window_resumes_with_the_latest_frame(tmp_path):
    import json

    from tactilab.policy.train.config import TrainConfig, resume_config

    config = TrainConfig(dataset="lab", data_dir=tmp_path)
    preset = config.resolved_preset().to_dict()
    old = {k: v for k, v in preset.items() if k != "evetac_window_frames"}
    for name, saved, expected in (("old", old, 1), ("new", preset, preset["evetac_window_frames"])):
        run = tmp_path / name
        run.mkdir()
        (run / "config.json").write_text(json.dumps({"train_config": config.to_dict(), "preset": saved}))
        assert resume_config(run).resolved_preset().evetac_window_frames == expected
