"""Training and test datasets from a recorded dataset: database rows → episodes → split → samples."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from sqlalchemy.orm import sessionmaker

from ...backend.demos import DemoSummary, list_demos
from ...backend.storage.episode_store import EpisodeReader
from .sequence_dataset import SequenceConfig, SequenceDataset
from .split import Split, split_by_pose


@dataclass
class RecordedDatasets:
    """Train and test :class:`SequenceDataset` of one recorded dataset, and how it was split."""

    train: SequenceDataset
    test: SequenceDataset | None
    split: Split | None
    train_demos: list[DemoSummary]
    test_demos: list[DemoSummary]


def complete_demos(data_dir: Path, sessions: sessionmaker, dataset: str) -> list[tuple[DemoSummary, EpisodeReader]]:
    """The dataset's ``complete`` demos with their episodes open; KeyError if it holds none."""
    demos = [d for d in list_demos(sessions, dataset) if d.status == "complete"]
    if not demos:
        raise KeyError(f"dataset {dataset!r} has no complete demos")
    return [(d, EpisodeReader(Path(data_dir) / d.episode_path)) for d in demos]


def build_datasets(
    data_dir: Path,
    sessions: sessionmaker,
    dataset: str,
    config: SequenceConfig | None = None,
    split: str = "thesis",
    seed: int = 0,
) -> RecordedDatasets:
    """Train/test datasets of ``dataset``.

    ``split="thesis"``: the per-pose split of thesis §5.3.1 (normalisation fitted
    on the train demos only, the test dataset reuses it). ``split="none"``: all
    demos train, no test set (tiny datasets).
    """
    pairs = complete_demos(data_dir, sessions, dataset)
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
