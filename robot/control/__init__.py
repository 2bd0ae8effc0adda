"""tactilab.robot.control: Cartesian impedance control of the Panda (thesis §3.2, §4.4-4.5).

Poses are ``[x, y, z, qx, qy, qz, qw]`` (m, scalar-last unit quaternion).
"""

from tactilab.robot.control.impedance import CartesianImpedanceController, ImpedanceConfig
from tactilab.robot.control.interpolation import interpolate_chunk, slerp
from tactilab.robot.control.safety import SafetyConfig, SafetyGuard
from tactilab.robot.control.target_feed import TargetFeed
from tactilab.robot.control.trajectory_buffer import TrajectoryBuffer, TrajectoryBufferStats

__all__ = [
    "CartesianImpedanceController",
    "ImpedanceConfig",
    "interpolate_chunk",
    "slerp",
    "SafetyConfig",
    "SafetyGuard",
    "TargetFeed",
    "TrajectoryBuffer",
    "TrajectoryBufferStats",
]
