"""Record a few simulated demonstrations, then turn them into training samples.

    python examples/record_and_sample.py --data-dir /tmp/tactilab_example

Records the ``tiny`` plan (3 demos) into a dataset, prints the Table 5.1 grid
of what was recorded, and draws one augmented training batch for the full
sensor set {RealSense, GelSight, Evetac} at f_ds = 10 Hz, T_o = 2, T_p = 10.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from tactilab.backend.demos.catalog import dataset_stats
from tactilab.backend.demos.collection import collect
from tactilab.backend.storage.db import default_database_url, init_db
from tactilab.backend.training.demo_source import training_demos
from tactilab.policy.data.recorded import build_datasets
from tactilab.policy.data.sequence_dataset import SequenceConfig, make_loader


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", default="example_data")
    args = parser.parse_args()
    data_dir = Path(args.data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    sessions = init_db(default_database_url(data_dir))

    summary = collect(data_dir, sessions, "example", "tiny", resume=True, workers=2)
    print(f"recorded {summary['recorded']} demos ({summary['already_present']} already there)")
    stats = dataset_stats(sessions, "example")
    print("complete demos per pose:", {c: {a: n for a, n in row.items() if n} for c, row in stats["counts_grid"].items()})

    sets = build_datasets(training_demos(data_dir, "example"), SequenceConfig(), split="none")
    batch = next(iter(make_loader(sets.train, batch_size=8, seed=0)))
    print(f"{len(sets.train)} training samples; one batch:")
    for key, value in batch.items():
        print(f"  {key:16s} {tuple(value.shape)} {value.dtype}")


if __name__ == "__main__":
    main()
