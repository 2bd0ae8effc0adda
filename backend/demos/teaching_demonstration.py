"""A demonstration recorded on hardware: the robot in teaching mode, a person guides it.

The simulator's counterpart is :mod:`~tactilab.backend.demos.sim_demonstration` (the scripted
expert drives). Both store every stream into one crash-safe episode; here the
demonstration ends when the operator says so (stop) or at the time limit, and its outcome
is what the operator reports (``unlabelled`` until then).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

from tactilab.backend.demos.sim_demonstration import DemoOutcome
from tactilab.policy.episodes.format import EVENT_STREAM, default_stream_specs
from tactilab.policy.episodes.writer import EpisodeWriter
from tactilab.robot.interfaces import RobotMode, WorkCell
from tactilab.robot.sim.cell import MatchPose

UNLABELLED = "unlabelled"
"""Outcome of a hardware demonstration the operator has not labelled."""
DEFAULT_TIME_LIMIT_S = 120.0
"""A kinesthetic demonstration longer than this is cut (the operator forgot to stop)."""


def record_teaching_demonstration(
    episode_path: Path,
    pose: MatchPose,
    cell: WorkCell,
    stop: threading.Event,
    backend: str,
    time_limit_s: float = DEFAULT_TIME_LIMIT_S,
    outcome: dict | None = None,
) -> DemoOutcome:
    """Put the robot into teaching mode and store every stream of ``cell`` until ``stop`` is set.

    Time stamps are stored relative to the start of the recording (s). ``outcome`` is a
    mutable dict the caller may fill with ``{"outcome": "lit"}`` before setting ``stop``
    (the operator's label). The robot is back in impedance mode, holding its pose, when
    this returns — also when writing failed.
    """
    started_wall = time.perf_counter()
    fitted = {"proprio", *cell.sensors} | ({EVENT_STREAM} if "evetac" in cell.sensors else set())
    specs = {
        name: spec
        for name, spec in default_stream_specs(
            gelsight_shape=_shape(cell, "gelsight", (120, 160, 3)),
            evetac_shape=_shape(cell, "evetac", (120, 160)),
            realsense_shape=_shape(cell, "realsense", (480, 640, 3)),
            proprio_rate_hz=float(getattr(getattr(cell, "config", None), "proprio_rate_hz", 600.0)),
        ).items()
        if name in fitted
    }
    attrs = {
        "robot_backend": backend,
        "coverage_class_mm": pose.coverage_mm,
        "angle_class_deg": pose.angle_deg,
        "seed": None,
        "proprio_rate_hz": specs["proprio"].rate_hz,
    }
    writer = EpisodeWriter(episode_path, specs, attrs, copy_payloads=True)
    t0 = cell.time_s()

    def append(stream: str, t_s: float, payload: object) -> None:
        if t_s >= t0:  # samples captured before the start belong to no demonstration
            writer.append(stream, t_s - t0, payload)

    unsubscribe = cell.subscribe(append)
    cell.robot.set_mode(RobotMode.TEACHING)
    try:
        stop.wait(time_limit_s)
        unsubscribe()
        writer.close("complete")
    except BaseException:
        unsubscribe()
        writer.close("incomplete")
        raise
    finally:
        cell.robot.set_mode(RobotMode.IMPEDANCE)
    label = (outcome or {}).get("outcome") or UNLABELLED
    return DemoOutcome(
        outcome=label,
        true_coverage_mm=pose.coverage_mm,
        true_angle_deg=pose.angle_deg,
        duration_s=cell.time_s() - t0,
        events={},
        frame_counts=dict(writer.frame_counts),
        status="complete",
        wall_s=time.perf_counter() - started_wall,
        bytes_on_disk=writer.bytes_on_disk(),
    )


def _shape(cell: WorkCell, name: str, default: tuple[int, ...]) -> tuple[int, ...]:
    sensor = cell.sensors.get(name)
    return tuple(sensor.frame_shape) if sensor is not None else default
