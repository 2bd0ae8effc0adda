"""How much recording costs the simulated cell: rtf with / without the episode writer, MB per demo."""

from __future__ import annotations

import shutil
import statistics
import tempfile
from pathlib import Path

from tactilab.backend.demos.sim_demonstration import episode_attrs
from tactilab.policy.episodes.format import default_stream_specs
from tactilab.policy.episodes.writer import EpisodeWriter
from tactilab.robot.sim.cell import MatchPose, SimCellConfig
from tactilab.robot.sim.sim_bench import run_demo


def bench_recording(repeats: int = 3, pose: MatchPose = MatchPose(14.0, 10.0)) -> dict:
    """Same seeded demonstration with and without recording, ``repeats`` times; medians.

    ``record_rtf_ratio`` = rtf(recording) / rtf(not recording), measured pairwise
    in one run so that machine load cancels out.
    """
    ratios, mb, rtf_plain, rtf_recording = [], [], [], []
    config = SimCellConfig()
    run_demo(pose, 0, config)  # load the model and warm the caches outside the timing
    with tempfile.TemporaryDirectory(prefix="tactilab-bench-") as tmp:
        for seed in range(repeats):
            cell, _, wall_plain = run_demo(pose, seed, config)
            path = Path(tmp) / f"{seed}.zarr"
            writers: list[EpisodeWriter] = []
            attach = _recording_observer(path, episode_attrs(pose, seed, config), writers)
            recorded, _, wall_recording = run_demo(pose, seed, config, observer=attach)
            writers[0].close("complete")
            rtf_plain.append(cell.time_s() / wall_plain)
            rtf_recording.append(recorded.time_s() / wall_recording)
            ratios.append(rtf_recording[-1] / rtf_plain[-1])
            mb.append(writers[0].bytes_on_disk() / 1e6)
            shutil.rmtree(path, ignore_errors=True)
    return {
        "record_rtf_ratio": round(statistics.median(ratios), 3),
        "rtf_recording": round(statistics.median(rtf_recording), 2),
        "rtf_not_recording": round(statistics.median(rtf_plain), 2),
        "mb_per_demo": round(statistics.median(mb), 2),
        "demo_s": round(cell.time_s(), 2),
        "repeats": repeats,
    }


def _recording_observer(path: Path, attrs: dict, writers: list[EpisodeWriter]):
    """A ``run_demo`` observer that records every stream of the cell into ``path`` (the writer
    is appended to ``writers`` so the caller can close it and read its size)."""

    def attach(cell, _demo) -> None:
        writer = EpisodeWriter(path, default_stream_specs(), attrs)
        writers.append(writer)
        cell.subscribe(writer.append)

    return attach
