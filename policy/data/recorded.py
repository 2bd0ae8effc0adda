"""Training and test datasets from recorded demos: episodes → split → samples.

Which demos a dataset holds is the catalog's business (the backend reads it from the
database); this module only needs each demo's id, pose label and episode folder.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from tactilab.policy.data.sequence_dataset import SequenceConfig, SequenceDataset
from tactilab.policy.data.split import Split, split_by_pose
from tactilab.policy.episodes.writer import EpisodeReader


@dataclass(frozen=True)
class RecordedDemo:
    """One complete recorded demo as training sees it."""

    id: int
    coverage_class_mm: float
    angle_class_deg: float
    episode_dir: Path


@dataclass
class RecordedDatasets:
    """Train and test :class:`SequenceDataset` of one recorded dataset, and how it was split."""

    train: SequenceDataset
    test: SequenceDataset | None
    split: Split | None
    train_demos: list[RecordedDemo]
    test_demos: list[RecordedDemo]


def open_episodes(demos: Sequence[RecordedDemo]) -> list[tuple[RecordedDemo, EpisodeReader]]:
    """Each demo with its episode open for reading; KeyError if there is none."""
    if not demos:
        raise KeyError("no complete demos to train on")
    return [(d, EpisodeReader(Path(d.episode_dir))) for d in demos]


def build_datasets(
    demos: Sequence[RecordedDemo],
    config: SequenceConfig | None = None,
    split: str = "thesis",
    seed: int = 0,
) -> RecordedDatasets:
    """Train/test datasets of ``demos``.

    ``split="thesis"``: the per-pose split of thesis §5.3.1 (normalisation fitted
    on the train demos only, the test dataset reuses it). ``split="none"``: all
    demos train, no test set (tiny datasets).
    """
    pairs = open_episodes(demos)
    if split == "thesis":
        chosen = split_by_pose([(d.coverage_class_mm, d.angle_class_deg) for d, _ in pairs], seed=seed)
        train_pairs = [pairs[i] for i in chosen.train]
        test_pairs = [pairs[i] for i in chosen.test]
    elif split == "none":
        chosen, train_pairs, test_pairs = None, pairs, []
    else:
        raise ValueError(f"split must be 'thesis' or 'none', got {split!r}")
    train = SequenceDataset([e for _, e in train_pairs], config, train=True, seed=seed, episode_ids=[d.id for d, _ in train_pairs])
    test = (
        SequenceDataset([e for _, e in test_pairs], config, normalizers=train.normalizers, train=False, seed=seed, episode_ids=[d.id for d, _ in test_pairs])
        if test_pairs
        else None
    )
    return RecordedDatasets(train, test, chosen, [d for d, _ in train_pairs], [d for d, _ in test_pairs])
