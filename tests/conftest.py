"""Small fixtures and helpers shared by the tests: the simulated cell's (tests/test_sim_*.py) and the tiny policy exports."""

from __future__ import annotations

import hashlib
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from tactilab.robot.sim.cell import MatchPose, SimCellConfig, SimWorkCell
from tactilab.robot.sim.demonstrator import Demonstrator


@pytest.fixture(scope="session")
def export_root(tmp_path_factory) -> Path:
    """Where the session's tiny policy exports go (shared by the export and runtime tests)."""
    root = tmp_path_factory.getbasetemp() / "policy-exports"
    root.mkdir(exist_ok=True)
    return root


@pytest.fixture(scope="session")
def main_export(export_root):
    """The tiny all-sensor export with fp16 and int8 variants, once per session."""
    from tactilab.policy.export.untrained import SENSORS, cached_export

    return cached_export(export_root, SENSORS, exporter="dynamo", fp16=True, int8=True, threads=1)


DEMO_POSE = MatchPose(14.0, 10.0)
"""The pose and seed of the issue's CLI example (``sim run --coverage 14 --angle 10 --seed 3``)."""
DEMO_SEED = 3


@pytest.fixture
def fast_config() -> SimCellConfig:
    """Physics only: no sensor rendering (about twice as fast; never changes the physics)."""
    return SimCellConfig(render_sensors=False)


def _digest(data: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(data).tobytes()).hexdigest()


def record_streams(cell: SimWorkCell, demo: Demonstrator | None = None) -> dict[str, list]:
    """Subscribe to ``cell`` and log every sample by stream name.

    ``proprio``: (t, RobotState); ``evetac_events``: (t, count, field names, sha256, demo phase);
    sensor frames: (t, index, shape, dtype, sha256 of the bytes, demo phase). Digests instead of
    frames keep a whole demonstration in a few hundred kB and still compare bit for bit.
    """
    log: dict[str, list] = defaultdict(list)

    def on_sample(stream: str, t_s: float, payload: object) -> None:
        phase = demo.phase if demo is not None else None
        if stream == "proprio":
            log[stream].append((t_s, payload))
        elif stream == "evetac_events":
            log[stream].append((t_s, len(payload), payload.dtype.names, _digest(payload), phase))
        else:
            data = payload.data
            log[stream].append((t_s, payload.index, data.shape, data.dtype, _digest(data), phase))

    cell.subscribe(on_sample)
    return log
