"""Throughput of the training loader (figure ``samples_per_s`` of the dataset issue).

Builds a synthetic in-memory dataset of realistic size and shapes (default 20 episodes
× 8 s ≈ 80 steps at 10 Hz, all streams at their recording rates and shapes, frames
through the same preprocessing), then times full training batches — fetch, RandomCrop,
ColorJitter, RandomAutoContrast, Gaussian noise, normalisation — for the full sensor set
{realsense, gelsight, evetac} in a single process. Reports the median over timed passes
after a warm-up. Run: ``python -m tactilab.policy.data.loader_bench --json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from typing import Sequence

import torch

from tactilab.policy.data.sequence_dataset import SENSORS, SequenceConfig, SequenceDataset, make_loader
from tactilab.policy.data.synthetic import synthetic_episode


class _LazyEpisodes(Sequence):
    """Builds each synthetic episode on access, so only one is held in raw form at a time."""

    def __init__(self, n: int, duration_s: float, seed: int):
        self.n, self.duration_s, self.seed = n, duration_s, seed

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i):
        if not 0 <= i < self.n:
            raise IndexError(i)
        return synthetic_episode(duration_s=self.duration_s, seed=self.seed + i)


def bench_loader(
    batch_size: int = 64,
    steps: int = 20,
    passes: int = 5,
    warmup_steps: int = 5,
    n_episodes: int = 20,
    episode_s: float = 8.0,
    sensors: tuple[str, ...] = SENSORS,
    num_threads: int = 2,
    num_workers: int = 0,
    seed: int = 0,
) -> dict:
    """Samples per second of the augmenting training loader.

    ``steps`` batches per timed pass; ``samples_per_s`` is the median of ``passes`` passes
    (each pass: ``steps * batch_size / seconds``) after ``warmup_steps`` untimed batches.
    ``num_threads``: torch intra-op threads during the run (restored afterwards).
    """
    old_threads = torch.get_num_threads()
    torch.set_num_threads(num_threads)
    try:
        t0 = time.perf_counter()
        ds = SequenceDataset(
            _LazyEpisodes(n_episodes, episode_s, seed), SequenceConfig(sensors=tuple(sensors)), train=True, seed=seed
        )
        build_s = time.perf_counter() - t0
        loader = make_loader(
            ds, batch_size=batch_size, shuffle=True, num_workers=num_workers, seed=seed, drop_last=True
        )

        def batches():
            while True:
                yield from loader

        it = batches()
        for _ in range(warmup_steps):
            next(it)
        rates = []
        for _ in range(passes):
            t = time.perf_counter()
            for _ in range(steps):
                batch = next(it)
            rates.append(steps * batch_size / (time.perf_counter() - t))
        shapes = {k: list(v.shape) for k, v in batch.items()}
        return {
            "samples_per_s": statistics.median(rates),
            "samples_per_s_passes": rates,
            "batch_size": batch_size,
            "num_workers": num_workers,
            "num_threads": num_threads,
            "sensors": list(sensors),
            "dataset_samples": len(ds),
            "dataset_episodes": n_episodes,
            "image_mb_in_memory": sum(f.numel() for f in ds.frames.values()) / 1e6,
            "build_s": build_s,
            "batch_shapes": shapes,
        }
    finally:
        torch.set_num_threads(old_threads)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--passes", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    a = ap.parse_args(argv)
    r = bench_loader(a.batch_size, a.steps, a.passes, n_episodes=a.episodes, num_threads=a.threads)
    if a.json:
        print(json.dumps(r))
    else:
        print(
            f"samples_per_s {r['samples_per_s']:.0f} "
            f"(median of {a.passes}; batch {a.batch_size}, {a.threads} threads)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
