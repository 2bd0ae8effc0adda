"""The real Franka Panda behind :class:`~tactilab.robot.interfaces.Robot`, through panda-py (libfranka).

Same contract as :class:`~tactilab.robot.sim.sim_robot.SimRobot`: targets pass our
:class:`SafetyGuard`, the trajectory buffer overrides the last commanded target while it
holds points (the latest chunk wins), a contact force above the limit latches a stop, and
:meth:`PandaRobot.safety_report` has the simulator's keys.

panda-py's C++ thread runs libfranka's 1 kHz torque loop with its ``CartesianImpedance``
controller (our gains). Our Python control thread reads the state, publishes it as
``"proprio"`` and hands the filtered target to ``set_control``. It paces itself with
``time.sleep``, not ``Panda.create_context``: ``PandaContext.ok()`` sleeps in C++ holding
the GIL, which would starve the server's other threads.

Stopping (e-stop, libfranka error, force stop) ends the controller; the robot, back in
libfranka's idle mode, holds its joints with its own controller (brakes stay open), or
after a reflex stays halted in reflex mode until :meth:`PandaRobot.reset` restarts the
controller (panda-py runs libfranka's automatic error recovery first). This is a software
stop: the external activation device stays the safety device.
"""

from __future__ import annotations

import importlib.util
import math
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from tactilab.robot.control import ImpedanceConfig, SafetyConfig, SafetyGuard, TargetFeed, TrajectoryBuffer
from tactilab.robot.drivers import panda_connect
from tactilab.robot.drivers.errors import DeviceUnavailable, first_line, import_driver_module
from tactilab.robot.drivers.panda_connect import CONNECT_FIX, DEVICE, fci_reachable, import_panda_py, open_panda
from tactilab.robot.drivers.panda_state import active_errors, pose_from_o_t_ee, robot_state_from_libfranka
from tactilab.robot.interfaces import Robot, RobotMode, RobotState

__all__ = ["PandaConfig", "PandaRobot", "panda_status", "fci_reachable"]

MIN_PROPRIO_RATE_HZ = 600.0  # recordings need proprioception at least this fast
MAX_LAG_S = 0.02  # further behind than this, the control thread drops missed ticks instead of racing through them
FAULT_RETRY_S = 0.05  # between tries while every tick fails (robot unplugged): retrying at 1 kHz would only spin


@dataclass(frozen=True)
class PandaConfig:
    """How to reach and control the Panda.

    impedance: our controller's gains: ``task_stiffness`` → panda-py's diagonal 6×6
        impedance (N/m, N·m/rad), ``nullspace_stiffness`` → its scalar nullspace gain
        (N·m/rad, one value for all joints), ``error_smoothing_eta`` → its per-tick
        ``filter_coeff`` (panda-py low-passes the target rather than the error).
    damping_ratio: panda-py's damping is ``damping_ratio · 2 sqrt(K)``; 1.0 = our ``2 sqrt(K)``.
    nullspace_q_rad: joint pose (7,) the redundancy is pulled to; None: the pose at connect.
    control_rate_hz / state_rate_hz: Python control thread / ``"proprio"`` rate (Hz); the
        state rate is a divisor of the control rate, at least ``MIN_PROPRIO_RATE_HZ``.
    realtime: libfranka ``RealtimeConfig.kEnforce``; False (``kIgnore``) runs on a stock kernel.
    connect_timeout_s: how long the control unit may take to answer.
    trajectory_max_points: trajectory buffer capacity in control ticks.
    """

    robot_ip: str = "172.16.0.2"
    impedance: ImpedanceConfig = field(default_factory=ImpedanceConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    control_rate_hz: float = 1000.0
    state_rate_hz: float = 1000.0
    damping_ratio: float = 1.0
    nullspace_q_rad: tuple[float, ...] | None = None
    realtime: bool = False
    connect_timeout_s: float = 2.0
    trajectory_max_points: int = 4000

    def __post_init__(self) -> None:
        if not MIN_PROPRIO_RATE_HZ <= self.state_rate_hz <= self.control_rate_hz:
            raise ValueError(f"state_rate_hz must lie in [{MIN_PROPRIO_RATE_HZ:g}, control_rate_hz]")
        kn = np.broadcast_to(np.asarray(self.impedance.nullspace_stiffness, dtype=float), (7,))
        if np.ptp(kn) > 0:
            raise ValueError("panda-py takes one nullspace stiffness for all joints; give a single value")
        if self.nullspace_q_rad is not None and len(self.nullspace_q_rad) != 7:
            raise ValueError("nullspace_q_rad needs 7 joint positions")
        if self.damping_ratio <= 0 or self.connect_timeout_s <= 0 or self.trajectory_max_points < 1:
            raise ValueError("damping_ratio, connect_timeout_s and trajectory_max_points must be positive")

    def controller_kwargs(self) -> dict:
        """Keyword arguments of ``panda_py.controllers.CartesianImpedance`` for these gains."""
        kn = np.broadcast_to(np.asarray(self.impedance.nullspace_stiffness, dtype=float), (7,))
        return {
            "impedance": np.diag(np.asarray(self.impedance.task_stiffness, dtype=float)),
            "damping_ratio": float(self.damping_ratio),
            "nullspace_stiffness": float(kn[0]),
            "filter_coeff": float(self.impedance.error_smoothing_eta),
        }


def panda_status(config: PandaConfig | None = None, timeout_s: float = 1.0) -> tuple[bool, str]:
    """``tactilab doctor``'s check: is panda-python installed and does the robot's FCI answer? (ok, one line).

    Never constructs ``panda_py.Panda``: libfranka's connect can block for a minute on an
    unreachable address; a TCP connect with ``timeout_s`` answers the same question.
    """
    config = config or PandaConfig()
    if importlib.util.find_spec("panda_py") is None:
        return False, str(
            DeviceUnavailable(DEVICE, "Python package 'panda-python' is not installed", "pip install 'tactilab[panda]'")
        )
    try:
        module = import_driver_module("panda_py", DEVICE, "panda-python", "panda")
    except DeviceUnavailable as exc:
        return False, str(exc)
    ok, reason = fci_reachable(config.robot_ip, timeout_s)
    if ok:
        version = getattr(module, "__version__", "?")
        # Only TCP: libfranka's own handshake would claim the robot. A proxy on the way can accept too.
        return True, (
            f"{DEVICE}: TCP port {panda_connect.FCI_COMMAND_PORT} at {config.robot_ip} accepts connections "
            f"(panda-python {version}; the libfranka handshake runs at connect)"
        )
    return False, str(DeviceUnavailable(DEVICE, f"cannot connect to {config.robot_ip} ({reason})", CONNECT_FIX))


class PandaRobot(Robot):
    """A Franka Panda under panda-py's Cartesian impedance controller, with our safety guard.

    Args:
        config: address, gains, limits and rates (:class:`PandaConfig`).
        clock: the cell clock (s) that stamps every sample.
        publish: ``publish(stream, t_s, payload)``; gets ``("proprio", t_s, RobotState)`` at
            ``state_rate_hz`` on the control thread, so it must be quick.
        panda_module: the ``panda_py`` module or a stand-in with its API (tests); None imports it.

    Connects in the constructor (:class:`DeviceUnavailable`, one line, when it cannot) and
    starts in impedance mode targeting the pose the arm is in.
    """

    def __init__(
        self,
        config: PandaConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        publish: Callable[[str, float, object], None] | None = None,
        panda_module=None,
    ):
        self.config = config or PandaConfig()
        self.clock = clock
        self._publish = publish
        self.guard = SafetyGuard(self.config.safety)
        self.trajectory = TrajectoryBuffer(max_points=self.config.trajectory_max_points)
        self.feed = TargetFeed(self.guard, self.trajectory)
        self._lock = threading.RLock()
        self._mode = RobotMode.STOPPED
        self._controller = None
        self.faults = 0  # libfranka errors turned into stops; the latest one in last_error
        self.last_error: str | None = None
        self.publish_errors = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._module = panda_module if panda_module is not None else import_panda_py()
        self._panda = open_panda(self._module, self.config.robot_ip, self.config.realtime, self.config.connect_timeout_s)
        try:
            first = self._panda.get_state()
            q0 = self.config.nullspace_q_rad if self.config.nullspace_q_rad is not None else first.q
            self._nullspace_q = np.array(q0, dtype=float).reshape(7)
            self._latest = robot_state_from_libfranka(first, clock(), pose_from_o_t_ee(first.O_T_EE), self._mode)
            with self._lock:
                self.reset_target()
                self._start_impedance()
                self._mode = RobotMode.IMPEDANCE
        except Exception as exc:  # noqa: BLE001 — libfranka errors reach Python as RuntimeError of many kinds
            self._stop_controller_quietly()
            raise DeviceUnavailable(
                DEVICE,
                f"connected to {self.config.robot_ip} but cannot start control ({first_line(exc)})",
                "open the brakes in Desk, release the external activation device and clear any error in Desk",
            ) from None
        self._thread = threading.Thread(target=self._run, name="panda-control", daemon=True)
        self._thread.start()

    def _start_impedance(self) -> None:
        self._controller = self._module.controllers.CartesianImpedance(**self.config.controller_kwargs())
        self._panda.start_controller(self._controller)
        active = self.feed.active
        self._controller.set_control(active[:3], active[3:], self._nullspace_q)

    def _stop_controller_quietly(self) -> None:
        try:
            self._panda.stop_controller()
        except Exception:  # noqa: BLE001 — stopping after an error may raise that error again
            pass

    # --- targets, as SimRobot ----------------------------------------------------
    def reset_target(self) -> None:
        """Target the current pose and drop queued trajectory points (at start and when stopping)."""
        with self._lock:
            pose = pose_from_o_t_ee(self._panda.get_state().O_T_EE)
            self._hold(pose)

    def _hold(self, pose: np.ndarray) -> None:
        self.feed.reset(pose)

    @property
    def active_target(self) -> np.ndarray:
        """The target the controller tracks, after safety filtering (7,), a copy."""
        with self._lock:
            return self.feed.active.copy()

    def _next_target(self) -> np.ndarray:
        return self.feed.next()

    # --- Robot interface ---------------------------------------------------------
    def state(self) -> RobotState:
        with self._lock:
            sample = self._latest
            if sample.mode is not self._mode:
                sample = replace(sample, mode=self._mode, target_pose=self.feed.active.copy())
            return sample

    def command_target(self, pose: np.ndarray) -> None:
        pose = np.array(pose, dtype=float).reshape(7)
        if not math.isfinite(pose.sum()):
            raise ValueError("target pose must be finite")
        with self._lock:
            if self._refused_while_stopped():
                return
            self.feed.command(pose)

    def command_trajectory(self, points: np.ndarray, replace: bool = True) -> None:
        points = np.asarray(points, dtype=float)
        if points.ndim != 2 or points.shape[1] != 7 or not np.all(np.isfinite(points)):
            raise ValueError("trajectory points must be a finite (N, 7) array")
        with self._lock:
            if self._refused_while_stopped():
                return
            self.feed.push(points, replace=replace)

    def _refused_while_stopped(self) -> bool:
        if self._mode is RobotMode.STOPPED:
            self.guard.counters["held_while_stopped"] += 1
        return self._mode is RobotMode.STOPPED

    def set_mode(self, mode: RobotMode) -> None:
        """Impedance (controller restarted at the current pose, stop latch cleared), teaching
        (panda-py's gravity-compensated ``teaching_mode``) or stopped (controller ended).

        A libfranka error on the way leaves the robot STOPPED with the reason in
        :meth:`safety_report` rather than raising.
        """
        mode = RobotMode(mode)
        with self._lock:
            if mode is self._mode:
                return
            previous = self._mode
            try:
                if mode is RobotMode.TEACHING:
                    self._panda.stop_controller()
                    self._panda.teaching_mode(True)
                    self._hold(self.feed.active)
                elif mode is RobotMode.IMPEDANCE:
                    if previous is RobotMode.TEACHING:
                        self._panda.teaching_mode(False)
                    self.guard.reset()
                    self.reset_target()
                    self._start_impedance()
                else:
                    self._panda.stop_controller()
                    self.reset_target()
                self._mode = mode
            except Exception as exc:  # noqa: BLE001 — libfranka errors reach Python as RuntimeError
                self._fault(exc)

    @property
    def mode(self) -> RobotMode:
        return self._mode

    def safety_report(self) -> dict:
        with self._lock:
            return {
                **self.guard.counters,
                "stopped": self.guard.stopped,
                "stop_reason": self.guard.stop_reason,
                "trajectory": self.trajectory.stats.as_dict(),
            }

    def estop(self, reason: str = "e-stop") -> None:
        """Stop motion now: end the controller (the robot holds where it is), drop queued points."""
        with self._lock:
            self.set_mode(RobotMode.STOPPED)
            if self.guard.stop_reason is None:
                self.guard.stopped = True
                self.guard.stop_reason = reason

    def reset(self) -> None:
        """Leave a stop: impedance again at the current pose, stop latch and counters cleared."""
        self.set_mode(RobotMode.IMPEDANCE)

    @property
    def control_alive(self) -> bool:
        """Whether the control thread runs (False only after :meth:`close`)."""
        return self._thread is not None and self._thread.is_alive()

    def close(self, timeout_s: float = 2.0) -> None:
        """End the control thread and the controller; the robot holds where it is."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
        with self._lock:
            self._stop_controller_quietly()
            self._mode = RobotMode.STOPPED
            self._hold(self.feed.active)

    # --- control thread ----------------------------------------------------------
    def _fault(self, exc: BaseException) -> None:
        """A libfranka error: STOPPED, the first stop reason kept, the target held (the state may be unreadable)."""
        self.faults += 1
        self.last_error = first_line(exc)
        self._mode = RobotMode.STOPPED
        if not self.guard.stopped:
            self.guard.stopped = True
            self.guard.stop_reason = f"safety_stop: {self.last_error}"
        self._stop_controller_quietly()
        self._hold(self.feed.active)

    def _tick(self) -> RobotState:
        panda = self._panda
        with self._lock:
            mode = self._mode
            if mode is not RobotMode.STOPPED:
                panda.raise_error()  # rethrows what panda-py's control loop caught (reflex, comm. violation…)
                if not panda.is_moving():
                    panda.raise_error()  # the loop may have stored it just after the first look
                    flags = active_errors(panda.get_state())
                    raise RuntimeError(f"libfranka control loop ended {flags}".strip())
            state = panda.get_state()
            sample = robot_state_from_libfranka(state, self.clock(), self.feed.active, mode)
            if mode is RobotMode.IMPEDANCE:
                target = self._next_target()
                self._controller.set_control(target[:3], target[3:], self._nullspace_q)
                # Only in impedance: while teaching, the wrench estimate is the operator's hand.
                if self.guard.check_wrench(sample.external_wrench):
                    panda.stop_controller()
                    self._mode = RobotMode.STOPPED
                    self._hold(sample.ee_pose)
                sample = replace(sample, mode=self._mode, target_pose=self.feed.active.copy())
            self._latest = sample
            return sample

    def _emit(self, sample: RobotState) -> None:
        try:
            self._publish("proprio", sample.t_s, sample)
        except Exception:  # noqa: BLE001 — a failing subscriber must not stop the robot
            self.publish_errors += 1

    def _run(self) -> None:
        period_s = 1.0 / self.config.control_rate_hz
        every = max(1, round(self.config.control_rate_hz / self.config.state_rate_hz))
        deadline = time.perf_counter()
        tick = 0
        failing = False
        while not self._stop.is_set():
            try:
                sample = self._tick()
                failing = False
                if tick % every == 0 and self._publish is not None:
                    self._emit(sample)
            except Exception as exc:  # noqa: BLE001 — every libfranka error becomes a stop, never a dead thread
                with self._lock:
                    self._fault(exc)
                if failing:
                    self._stop.wait(FAULT_RETRY_S)
                    deadline = time.perf_counter()
                failing = True
            tick += 1
            deadline += period_s
            delay = deadline - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            elif delay < -MAX_LAG_S:  # far behind: drop the missed ticks rather than race through them
                deadline = time.perf_counter()
