"""The simulated Panda seen through the :class:`~tactilab.robot.interfaces.Robot` interface."""

from __future__ import annotations

import math
from typing import Callable, Protocol

import numpy as np

from tactilab.robot.control import CartesianImpedanceController, SafetyConfig, SafetyGuard, TargetFeed, TrajectoryBuffer
from tactilab.robot.interfaces import Robot, RobotMode, RobotState
from tactilab.robot.rotations import rotation_to_quaternion_xyzw

JOINT_LIMIT_CHECK_TICKS = 5
"""Joint limits are checked every 5 ms: a limit is a slow event and the check costs µs."""


class ArmStateSource(Protocol):
    """What the simulated robot reads from its cell each tick: the clock and the measured arm.

    The simulated work cell satisfies it; the robot needs nothing else of the cell, so it
    can be driven (and tested) by anything that integrates the arm.
    """

    tick: int
    """Control ticks since the start (1 ms each at 1 kHz)."""
    q: np.ndarray
    """Joint positions (7,), rad."""
    dq: np.ndarray
    """Joint velocities (7,), rad/s."""
    ee_position: np.ndarray
    """TCP position (3,) in the base frame, m."""
    ee_rotation: np.ndarray
    """TCP orientation, 3×3 rotation matrix base ← TCP."""

    def time_s(self) -> float:
        """The cell's clock, s."""
        ...


class SimRobot(Robot):
    """Impedance-controlled arm of a simulated work cell; same contract as a real Panda.

    Targets pass through :class:`SafetyGuard` every tick (workspace box, step
    limits); the trajectory buffer, when it holds points, overrides the last
    directly commanded target — that is how policy chunks reach the arm.

    Args:
        arm: the clock and the measured arm state (the cell).
        controller: the impedance controller that turns targets into torques.
        safety: workspace box, step and force limits.
        joint_limits_rad: ``(lower, upper)`` joint positions (7,) beyond which the robot stops.
    """

    def __init__(
        self,
        arm: ArmStateSource,
        controller: CartesianImpedanceController,
        safety: SafetyConfig,
        joint_limits_rad: tuple[np.ndarray, np.ndarray],
    ):
        self._arm = arm
        self._joint_lower_rad, self._joint_upper_rad = joint_limits_rad
        self.controller = controller
        self.guard = SafetyGuard(safety)
        self.trajectory = TrajectoryBuffer(max_points=4000)
        self.feed = TargetFeed(self.guard, self.trajectory)
        self._mode = RobotMode.IMPEDANCE
        self._wrench_estimate = np.zeros(6)
        self.perturbing = False
        self.joint_limit_stop = False

    def reset_target(self) -> None:
        """Target the current pose (used at start and when stopping)."""
        self.feed.reset(self.ee_pose())

    def ee_pose(self) -> np.ndarray:
        arm = self._arm
        return np.concatenate([arm.ee_position, rotation_to_quaternion_xyzw(arm.ee_rotation)])

    @property
    def wrench_estimate(self) -> np.ndarray:
        """Latest estimated external wrench at the TCP (6,), N and N·m (not a copy)."""
        return self._wrench_estimate

    @property
    def active_target(self) -> np.ndarray:
        """The target the controller tracks this tick, after safety filtering (7,), a copy."""
        return self.feed.active.copy()

    # --- Robot interface ----------------------------------------------------
    def state(self) -> RobotState:
        arm = self._arm
        return RobotState(
            t_s=arm.time_s(),
            q_rad=arm.q.copy(),
            dq_rad_per_s=arm.dq.copy(),
            ee_pose=self.ee_pose(),
            external_wrench=self._wrench_estimate.copy(),
            target_pose=self.feed.active.copy(),
            mode=self._mode,
        )

    def command_target(self, pose: np.ndarray) -> None:
        if self._mode is RobotMode.STOPPED:
            self.guard.counters["held_while_stopped"] += 1
            return
        pose = np.array(pose, dtype=float).reshape(7)
        if not math.isfinite(pose.sum()):
            raise ValueError("target pose must be finite")
        self.feed.command(pose)

    def command_trajectory(self, points: np.ndarray, replace: bool = True) -> None:
        if self._mode is RobotMode.STOPPED:
            self.guard.counters["held_while_stopped"] += 1
            return
        points = np.asarray(points, dtype=float)
        if points.ndim != 2 or points.shape[1] != 7 or not np.all(np.isfinite(points)):
            raise ValueError("trajectory points must be a finite (N, 7) array")
        self.feed.push(points, replace=replace)

    def set_mode(self, mode: RobotMode) -> None:
        mode = RobotMode(mode)
        if mode is self._mode:
            return
        if mode is RobotMode.IMPEDANCE:
            self.guard.reset()
            self.joint_limit_stop = False
            self.controller.reset()
        self._mode = mode
        if mode in (RobotMode.STOPPED, RobotMode.IMPEDANCE):
            self.reset_target()

    @property
    def mode(self) -> RobotMode:
        return self._mode

    def safety_report(self) -> dict:
        return {
            **self.guard.counters,
            "stopped": self.guard.stopped or self.joint_limit_stop,
            "stop_reason": self.guard.stop_reason,
            "trajectory": self.trajectory.stats.as_dict(),
        }

    def estop(self, reason: str = "e-stop") -> None:
        """Stop motion now: hold the current pose, drop queued trajectory points."""
        self.set_mode(RobotMode.STOPPED)
        if self.guard.stop_reason is None:
            self.guard.stopped = True
            self.guard.stop_reason = reason

    # --- called by the cell every tick -------------------------------------
    def control_torque(self, q, dq, jacobian, position, rotation) -> np.ndarray:
        """Joint torque (7,) for this tick (gravity is compensated separately)."""
        if self._mode is RobotMode.TEACHING:
            return np.zeros(7)
        active = self.feed.next() if self._mode is RobotMode.IMPEDANCE else self.feed.active
        return self.controller.torque(q, dq, jacobian, position, rotation, active[:3], active[3:])

    def after_tick(self, wrench_estimate: Callable[[], np.ndarray]) -> None:
        """Update the wrench estimate and latch a safety stop if a limit is exceeded."""
        self._wrench_estimate = wrench_estimate()
        if self._mode is RobotMode.STOPPED:
            return
        if self.guard.check_wrench(self._wrench_estimate):
            self._stop_holding()
            return
        arm = self._arm
        if arm.tick % JOINT_LIMIT_CHECK_TICKS == 0:
            if np.any(arm.q < self._joint_lower_rad) or np.any(arm.q > self._joint_upper_rad):
                self.joint_limit_stop = True
                self.guard.stopped = True
                self.guard.stop_reason = "joint limit reached"
                self._stop_holding()

    def _stop_holding(self) -> None:
        self._mode = RobotMode.STOPPED
        self.reset_target()
