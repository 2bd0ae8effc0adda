"""Benchmarks of the simulated cell: real-time factor and demonstrator success.

``tactilab bench sim`` and ``tactilab bench demonstrator`` print the dicts
these functions return. Speed is compared as ratios within one run (with
and without sensors) and reported as medians, because the machines are shared.
"""

from __future__ import annotations

import collections
import statistics
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Callable

from tactilab.robot.registry import build_workcell
from tactilab.robot.sim.cell import THESIS_POSES, MatchPose, SimCellConfig, SimWorkCell
from tactilab.robot.sim.demonstrator import Demonstrator


def run_demo(
    pose: MatchPose,
    seed: int,
    config: SimCellConfig | None = None,
    observer: Callable[[SimWorkCell, Demonstrator], None] | None = None,
) -> tuple[SimWorkCell, Demonstrator, float]:
    """One demonstration until the expert is done (or the time limit).

    Returns the cell, the expert and the wall time of the stepping alone (s),
    excluding model loading and renderer set-up. ``observer(cell, demonstrator)``
    is called before the first tick (to subscribe to streams).
    """
    config = config or SimCellConfig()
    cell: SimWorkCell = build_workcell("sim", config, pose=pose, seed=seed)
    demo = Demonstrator(cell)
    if observer is not None:
        observer(cell, demo)
    started = time.perf_counter()
    cell.run(config.time_limit_s, driver=demo)
    return cell, demo, time.perf_counter() - started


def bench_sim(repeats: int = 3, pose: MatchPose = MatchPose(14.0, 10.0)) -> dict:
    """Real-time factor of full demonstrations with and without sensor rendering.

    Each repeat runs the same seeded demonstration twice (sensors on / off);
    ``rtf`` is simulated s per wall s with all three sensors at their rates.
    """
    with_sensors, physics_only, per_frame = [], [], collections.defaultdict(list)
    started = time.perf_counter()
    build_workcell("sim", SimCellConfig(), pose=pose, seed=0)
    setup_ms = (time.perf_counter() - started) * 1e3
    started = time.perf_counter()
    build_workcell("sim", SimCellConfig(), pose=pose, seed=1)
    warm_setup_ms = (time.perf_counter() - started) * 1e3
    for seed in range(repeats):
        cell, _, wall = run_demo(pose, seed, SimCellConfig(render_sensors=True))
        with_sensors.append(cell.time_s() / wall)
        for name, sensor in cell.sensors.items():
            per_frame[name].append(cell.rig.ms_spent[name] / max(sensor.frames, 1))
        cell, _, wall = run_demo(pose, seed, SimCellConfig(render_sensors=False))
        physics_only.append(cell.time_s() / wall)
    return {
        "rtf": round(statistics.median(with_sensors), 2),
        "rtf_physics_only": round(statistics.median(physics_only), 2),
        "ms_per_frame_gelsight": round(statistics.median(per_frame["gelsight"]), 3),
        "ms_per_frame_evetac": round(statistics.median(per_frame["evetac"]), 3),
        "ms_per_frame_realsense": round(statistics.median(per_frame["realsense"]), 3),
        "first_cell_setup_ms": round(setup_ms, 1),
        "cell_setup_ms": round(warm_setup_ms, 1),
        "repeats": repeats,
        "simulated_s_per_repeat": round(cell.time_s(), 2),
    }


def _demo_outcome(args: tuple[float, float, int]) -> tuple[float, float, int, str]:
    coverage_mm, angle_deg, seed = args
    cell, _, _ = run_demo(MatchPose(coverage_mm, angle_deg), seed, SimCellConfig(render_sensors=False))
    return coverage_mm, angle_deg, seed, cell.result().outcome.value


def bench_demonstrator(seeds: int = 20, workers: int = 2, progress: Callable[[int, int], None] | None = None) -> dict:
    """Demonstrator success over the 18 thesis poses × ``seeds`` seeds, with grasp error.

    Sensors are not rendered: the expert acts on the true pose and the felt
    force only, so rendering would not change a single outcome.
    """
    jobs = [(p.coverage_mm, p.angle_deg, s) for p in THESIS_POSES for s in range(seeds)]
    started = time.perf_counter()
    outcomes: list[tuple[float, float, int, str]] = []
    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for result in pool.map(_demo_outcome, jobs, chunksize=4):
                outcomes.append(result)
                if progress:
                    progress(len(outcomes), len(jobs))
    else:
        for job in jobs:
            outcomes.append(_demo_outcome(job))
            if progress:
                progress(len(outcomes), len(jobs))
    per_pose: dict[str, list[bool]] = collections.defaultdict(list)
    for coverage, angle, _, outcome in outcomes:
        per_pose[f"{coverage:g}mm/{angle:+g}deg"].append(outcome == "lit")
    counts = collections.Counter(o for *_, o in outcomes)
    pose_rates = {k: sum(v) / len(v) for k, v in per_pose.items()}
    return {
        "success_rate": round(counts["lit"] / len(outcomes), 4),
        "min_pose_success_rate": round(min(pose_rates.values()), 4),
        "outcomes": dict(sorted(counts.items())),
        "per_pose_success": pose_rates,
        "trials": len(outcomes),
        "seeds_per_pose": seeds,
        "wall_s": round(time.perf_counter() - started, 1),
    }
