"""Simulated sensor renderers: GelSight Mini, Evetac and the wrist RealSense.

Each renderer turns a :class:`~tactilab.robot.sim.sensor_scene.SensorScene`
into the frame the real sensor would deliver; they never read the physics.
"""

from tactilab.robot.sim.sensors.evetac import EVENT_DTYPE, EvetacConfig, SimEvetac
from tactilab.robot.sim.sensors.gelsight import GelSightConfig, SimGelSight
from tactilab.robot.sim.sensors.realsense import RealSenseConfig, SimRealSense

__all__ = [
    "EVENT_DTYPE",
    "EvetacConfig",
    "GelSightConfig",
    "RealSenseConfig",
    "SimEvetac",
    "SimGelSight",
    "SimRealSense",
]
