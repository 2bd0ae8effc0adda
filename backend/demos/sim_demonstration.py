"""A demonstration recorded in the simulated cell: the scripted expert drives, every stream is stored.

On hardware a person guides the arm in teaching mode instead; the recorder
service treats both the same way (start → samples flow into the episode →
stop). This module is the simulator's side, usable in a worker process.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from tactilab.policy.episodes.format import default_stream_specs
from tactilab.policy.episodes.writer import EpisodeWriter
from tactilab.robot.registry import build_workcell
from tactilab.robot.sim.cell import MatchPose, SimCellConfig, SimWorkCell
from tactilab.robot.sim.demonstrator import Demonstrator, DemonstratorParams
from tactilab.robot.sim.jostle import JostleConfig, jostle_pushes

STEP_BLOCK_S = 0.05
"""Simulated time stepped between checks of stop requests and pacing (s)."""


@dataclass(frozen=True)
class DemoOutcome:
    """What one recorded demonstration produced."""

    outcome: str
    true_coverage_mm: float
    true_angle_deg: float
    duration_s: float
    events: dict
    frame_counts: dict
    status: str
    wall_s: float
    bytes_on_disk: int

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def episode_attrs(pose: MatchPose, seed: int, config: SimCellConfig) -> dict:
    """Metadata stored inside the episode itself (survives without the database)."""
    return {
        "robot_backend": "sim",
        "coverage_class_mm": pose.coverage_mm,
        "angle_class_deg": pose.angle_deg,
        "seed": seed,
        "proprio_rate_hz": config.proprio_rate_hz,
        "control_rate_hz": config.arm.control_rate_hz,
        "home_position_m": [float(v) for v in config.home_position_m],
    }


def record_sim_demonstration(
    episode_path: Path,
    pose: MatchPose,
    seed: int,
    config: SimCellConfig | None = None,
    stop: threading.Event | None = None,
    realtime: bool = False,
    on_cell: Callable[[SimWorkCell], None] | None = None,
    jostle: JostleConfig | None = None,
    demonstrator: DemonstratorParams | None = None,
) -> DemoOutcome:
    """Run the expert once in a fresh cell and store every stream into ``episode_path``.

    ``stop`` ends the demonstration early (the episode is still complete up to
    then); ``realtime`` paces simulated time to the wall clock (the live
    dashboard), otherwise it runs as fast as it can (collection).
    ``on_cell(cell)`` is called once the cell exists (for live views). ``jostle`` pushes the arm
    during the approach (:mod:`tactilab.robot.sim.jostle`); the pushes are stored in the episode.
    ``demonstrator``: the expert's ranges of choices (None: :class:`DemonstratorParams` defaults).
    """
    config = config or SimCellConfig()
    started = time.perf_counter()
    pushes = jostle_pushes(jostle, config.plate, seed) if jostle is not None else []
    cell: SimWorkCell = build_workcell("sim", config, pose=pose, seed=seed, perturbations=pushes)
    if on_cell is not None:
        on_cell(cell)
    specs = default_stream_specs(
        gelsight_shape=cell.sensors["gelsight"].frame_shape,
        evetac_shape=cell.sensors["evetac"].frame_shape,
        realsense_shape=cell.sensors["realsense"].frame_shape,
        proprio_rate_hz=config.proprio_rate_hz,
    )
    attrs = episode_attrs(pose, seed, config) | {
        "true_coverage_mm": cell.true_coverage_m * 1e3,
        "true_angle_deg": math.degrees(cell.true_angle_rad),
    }
    if pushes:
        attrs["jostle_pushes"] = [
            {
                "at_s": p.at_s,
                "duration_s": p.duration_s,
                "force_n": p.magnitude,
                "direction": list(p.direction),
                "until_contact": p.until_contact,
            }
            for p in pushes
        ]
    writer = EpisodeWriter(episode_path, specs, attrs)
    try:
        cell.subscribe(writer.append)
        demo = Demonstrator(cell, demonstrator or DemonstratorParams())
        while cell.time_s() < config.time_limit_s and not cell.finished:
            if stop is not None and stop.is_set():
                break
            cell.run(min(STEP_BLOCK_S, config.time_limit_s - cell.time_s()), driver=demo)
            if realtime:
                ahead = cell.time_s() - (time.perf_counter() - started)
                if ahead > 0:
                    time.sleep(ahead)
        result = cell.result()
        writer.close("complete")
    except BaseException:
        writer.close("incomplete")
        raise
    return DemoOutcome(
        outcome=result.outcome.value,
        true_coverage_mm=cell.true_coverage_m * 1e3,
        true_angle_deg=math.degrees(cell.true_angle_rad),
        duration_s=cell.time_s(),
        events={
            "first_contact_t_s": result.first_contact_t_s,
            "ignition_t_s": result.ignition_t_s,
            "break_t_s": result.break_t_s,
            "stroke": result.stroke,
        },
        frame_counts=dict(writer.frame_counts),
        status="complete",
        wall_s=time.perf_counter() - started,
        bytes_on_disk=writer.bytes_on_disk(),
    )
