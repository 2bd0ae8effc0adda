"""Small fixtures shared by the simulated-cell tests."""

from __future__ import annotations

import pytest

from tactilab.robot.sim.cell import MatchPose, SimCellConfig

DEMO_POSE = MatchPose(14.0, 10.0)
"""The pose and seed of the issue's CLI example (``sim run --coverage 14 --angle 10 --seed 3``)."""
DEMO_SEED = 3


@pytest.fixture
def fast_config() -> SimCellConfig:
    """Physics only: no sensor rendering (about twice as fast; never changes the physics)."""
    return SimCellConfig(render_sensors=False)
