"""The hardware-facing interfaces every work cell implements: simulator and real drivers alike.

Conventions used across tactilab:

* Poses are 7-vectors ``[x, y, z, qx, qy, qz, qw]``: position in metres in the
  robot base frame, orientation as a unit quaternion, scalar last.
* Wrenches are 6-vectors ``[fx, fy, fz, mx, my, mz]`` (N, N·m) in base-frame
  axes, moments about the TCP.
* Time stamps are seconds on the cell's clock (simulated time in the
  simulator, host monotonic time on hardware).
"""

from __future__ import annotations

import abc
import enum
from dataclasses import dataclass
from typing import Callable

import numpy as np


class RobotMode(str, enum.Enum):
    """What the robot's low-level loop is doing."""

    IMPEDANCE = "impedance"
    """Cartesian impedance control towards the commanded target pose."""
    TEACHING = "teaching"
    """Gravity compensated only: a person moves the arm by hand."""
    STOPPED = "stopped"
    """Holding the pose it had when stopped; new targets are ignored."""


@dataclass(frozen=True)
class RobotState:
    """One proprioceptive sample."""

    t_s: float
    q_rad: np.ndarray
    """Joint positions (7,)."""
    dq_rad_per_s: np.ndarray
    """Joint velocities (7,)."""
    ee_pose: np.ndarray
    """TCP pose (7,), position + quaternion (x, y, z, w)."""
    external_wrench: np.ndarray
    """Estimated external wrench at the TCP (6,), N and N·m, base-frame axes."""
    target_pose: np.ndarray
    """Impedance target the controller is tracking (7,)."""
    mode: RobotMode


@dataclass(frozen=True)
class SensorFrame:
    """One frame of a sensor stream with the time it was captured."""

    t_s: float
    index: int
    """Running frame number since the stream started (0-based)."""
    data: np.ndarray


class Robot(abc.ABC):
    """A 7-DoF arm under Cartesian impedance control."""

    @abc.abstractmethod
    def state(self) -> RobotState:
        """Latest proprioceptive sample."""

    @abc.abstractmethod
    def command_target(self, pose: np.ndarray) -> None:
        """Set the impedance target pose (7,). Safety clamps apply; ignored when stopped."""

    @abc.abstractmethod
    def command_trajectory(self, points: np.ndarray, replace: bool = True) -> None:
        """Queue 1 kHz target points (N, 7) in the trajectory buffer, published one per
        control tick; ``replace`` drops what is still pending (the latest chunk wins)."""

    @abc.abstractmethod
    def set_mode(self, mode: RobotMode) -> None:
        """Switch between impedance, teaching (gravity compensation) and stopped."""

    @property
    @abc.abstractmethod
    def mode(self) -> RobotMode:
        """Current mode."""

    @abc.abstractmethod
    def safety_report(self) -> dict:
        """Counts of every safety clamp so far and the stop reason, if any."""


class Sensor(abc.ABC):
    """A stream of frames at a nominal rate."""

    name: str
    rate_hz: float
    frame_shape: tuple[int, ...]
    frame_dtype: np.dtype

    @abc.abstractmethod
    def latest(self) -> SensorFrame | None:
        """Most recent frame, or None before the first one arrived."""


SampleCallback = Callable[[str, float, object], None]
"""``callback(stream_name, t_s, payload)`` for every new sample of any stream.

Streams: ``"proprio"`` (payload :class:`RobotState`), each sensor's name
(payload :class:`SensorFrame`) and ``"evetac_events"`` (a structured array
with fields t, x, y, p) where the sensor provides raw events.
"""


class WorkCell(abc.ABC):
    """Robot + sensors + scene, the unit the backend supervises."""

    robot: Robot
    sensors: dict[str, Sensor]

    @abc.abstractmethod
    def time_s(self) -> float:
        """The cell's clock (s)."""

    @abc.abstractmethod
    def subscribe(self, callback: SampleCallback) -> Callable[[], None]:
        """Receive every new sample; returns a function that unsubscribes."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release devices (no-op in the simulator)."""
