"""Record → read back → training samples, on real simulated demonstrations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tactilab.backend.demos.catalog import list_demos
from tactilab.backend.demos.collection import collect
from tactilab.backend.storage.db import default_database_url, init_db
from tactilab.backend.training.demo_source import training_demos
from tactilab.policy.data.downsample import align_episode
from tactilab.policy.data.recorded import build_datasets
from tactilab.policy.data.sequence_dataset import SequenceConfig, make_loader
from tactilab.policy.episodes.writer import EpisodeReader


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("roundtrip")
    sessions = init_db(default_database_url(data_dir))
    collect(data_dir, sessions, "tiny", "tiny", workers=2)
    return data_dir, sessions


def test_recorded_streams_are_monotonic_and_align_at_10_hz(tiny_dataset):
    data_dir, sessions = tiny_dataset
    for demo in list_demos(sessions, "tiny"):
        episode = EpisodeReader(data_dir / demo.episode_path)
        for stream in ("proprio", "gelsight", "evetac", "realsense"):
            t = episode.timestamps(stream)
            assert np.all(np.diff(t) > 0) and t[0] == 0.0
        alignment = align_episode(episode, ("proprio", "gelsight", "evetac", "realsense"), 10.0)
        ticks = alignment.tick_times_s
        assert np.allclose(np.diff(ticks), 0.1)
        assert len(ticks) >= int(demo.duration_s * 10) - 1
        for stream, index in alignment.indices.items():
            t = episode.timestamps(stream)
            assert np.all(t[index] <= ticks + 1e-6)  # at or before the tick …
            later = np.minimum(index + 1, len(t) - 1)
            assert np.all((t[later] > ticks + 1e-6) | (later == index))  # … and the latest such sample


def test_samples_have_policy_shapes_and_normalised_ranges(tiny_dataset):
    data_dir, sessions = tiny_dataset
    sets = build_datasets(training_demos(data_dir, "tiny"), SequenceConfig(), split="none")
    batch = next(iter(make_loader(sets.train, batch_size=16, shuffle=True, seed=1)))
    assert batch["obs.gelsight"].shape == (16, 2, 3, 108, 144)
    assert batch["obs.evetac"].shape == (16, 2, 1, 108, 144)
    assert batch["obs.realsense"].shape == (16, 2, 3, 120, 120)
    assert batch["obs.ee_pose"].shape == (16, 2, 7) and batch["action"].shape == (16, 10, 7)
    assert torch.isfinite(batch["action"]).all()
    assert batch["action"].abs().max() <= 1.0 + 1e-5
    # The first action of a sample is the pose of its first observation step (eq. 4.4).
    assert torch.allclose(batch["action"][:, 0], batch["obs.ee_pose"][:, 0], atol=1e-5)
    # Denormalising actions gives positions in front of the robot, near the plate.
    positions = sets.train.normalizers.lowdim["action"].inverse(batch["action"].reshape(-1, 7).numpy())[:, :3]
    assert np.all((positions[:, 0] > 0.2) & (positions[:, 0] < 0.8))


def test_a_single_sensor_combination_loads_only_that_sensor(tiny_dataset):
    data_dir, sessions = tiny_dataset
    sets = build_datasets(training_demos(data_dir, "tiny"), SequenceConfig(sensors=("gelsight",)), split="none")
    sample = sets.train[0]
    assert "obs.gelsight" in sample and "obs.realsense" not in sample and "obs.evetac" not in sample


def test_thesis_split_needs_enough_demos_per_pose(tiny_dataset):
    data_dir, sessions = tiny_dataset
    with pytest.raises(ValueError, match="pose"):
        build_datasets(training_demos(data_dir, "tiny"), SequenceConfig(), split="thesis")
