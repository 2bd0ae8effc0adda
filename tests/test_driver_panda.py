"""The Franka Panda driver (robot/drivers/panda.py) against a FAKE of the panda_py API.

There is no software Panda to connect to, so these tests check our adapter at the
boundary: a minimal stand-in for the ``panda_py`` module (``Panda`` with get_state,
start/stop_controller, teaching_mode, is_moving, raise_error, and
``controllers.CartesianImpedance`` recording every set_control call) is injected through
``PandaRobot(panda_module=...)``. Its API mirrors panda-python 1.1.1's signatures; the
libfranka state it returns has O_T_EE flattened column-major as libfranka does. The
pre-connect TCP probe talks to a real listening socket on 127.0.0.1 (the command port
constant is patched to it). What only a robot can show (libfranka's timing, real reflexes,
the wrench sign on hardware) is not tested here.
"""

from __future__ import annotations

import importlib.machinery
import math
import socket
import sys
import time
import types

import numpy as np
import pytest
from hardware_fakes import ROT_Z_90, START, FakePanda, column_major, fake_panda_py, free_port

from tactilab.robot.control import ImpedanceConfig
from tactilab.robot.drivers import panda_connect
from tactilab.robot.drivers.errors import DeviceUnavailable
from tactilab.robot.drivers.panda import PandaConfig, PandaRobot, panda_status
from tactilab.robot.drivers.panda_state import pose_from_o_t_ee, robot_state_from_libfranka
from tactilab.robot.interfaces import RobotMode

REFLEX = 'libfranka: Move command aborted: motion aborted by reflex! ["cartesian_reflex"]\ncontrol_command_success_rate: 0.97'


@pytest.fixture(scope="module")
def fci_listener():
    """A socket that accepts TCP connections like the control unit's FCI command port."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(64)
    yield server.getsockname()[1]
    server.close()


@pytest.fixture
def make_robot(fci_listener, monkeypatch):
    monkeypatch.setattr(panda_connect, "FCI_COMMAND_PORT", fci_listener)
    robots = []

    def make(**kwargs):
        module = fake_panda_py()
        robot = PandaRobot(PandaConfig(robot_ip="127.0.0.1"), clock=time.monotonic, panda_module=module, **kwargs)
        robots.append(robot)
        return robot, FakePanda.instances[-1]

    yield make
    for robot in robots:
        robot.close()


def wait_for(condition, timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.002)
    return condition()


def test_state_maps_column_major_o_t_ee_and_wrench():
    state = types.SimpleNamespace(
        q=[0.1] * 7, dq=[0.0] * 7, O_T_EE=column_major(ROT_Z_90, (0.45, -0.1, 0.3)), O_F_ext_hat_K=[1.0, 2.0, 3.0, 0.1, 0.2, 0.3]
    )
    sample = robot_state_from_libfranka(state, 1.5, np.zeros(7), RobotMode.IMPEDANCE)
    s = math.sqrt(0.5)
    # Read row-major, the same list would give -90° about z: (0, 0, -s, s) and a zero translation.
    np.testing.assert_allclose(sample.ee_pose, [0.45, -0.1, 0.3, 0.0, 0.0, s, s], atol=1e-12)
    np.testing.assert_allclose(sample.external_wrench, [-1.0, -2.0, -3.0, -0.1, -0.2, -0.3])
    assert sample.t_s == 1.5 and sample.mode is RobotMode.IMPEDANCE and sample.q_rad.shape == (7,)
    tilted = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # 90° about x
    np.testing.assert_allclose(pose_from_o_t_ee(column_major(tilted, (0, 0, 0)))[3:], [s, 0, 0, s], atol=1e-12)


def test_controller_gets_our_impedance_and_starts_at_current_pose(make_robot):
    robot, fake = make_robot()
    ctrl = fake.controllers[-1]
    np.testing.assert_array_equal(ctrl.impedance, np.diag(ImpedanceConfig().task_stiffness))
    assert ctrl.damping_ratio == 1.0 and ctrl.nullspace_stiffness == 1.0 and ctrl.filter_coeff == 0.1
    assert robot.mode is RobotMode.IMPEDANCE
    assert wait_for(lambda: len(ctrl.calls) > 5)
    np.testing.assert_allclose(ctrl.calls[-1][1], START)
    np.testing.assert_allclose(robot.state().target_pose, robot.state().ee_pose)


def test_targets_pass_the_safety_guard(make_robot):
    robot, fake = make_robot()
    ctrl = fake.controllers[-1]
    robot.command_target(np.array([2.0, 0.0, 0.01, 0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)]))
    hi, lo = robot.config.safety.workspace_max_m[0], robot.config.safety.workspace_min_m[2]
    assert wait_for(lambda: np.allclose(ctrl.calls[-1][1], (hi, 0.0, lo)))
    positions = ctrl.positions()
    assert positions[:, 0].max() <= hi and positions[:, 2].min() >= lo
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    assert steps.max() <= robot.config.safety.max_target_step_m + 1e-12
    report = robot.safety_report()
    assert report["workspace_clamps"] > 0 and report["step_clamps"] > 0 and not report["stopped"]


def test_trajectory_played_point_by_point_and_latest_chunk_wins(make_robot):
    robot, fake = make_robot()
    ctrl = fake.controllers[-1]
    quat = robot.state().ee_pose[3:]
    chunk = np.array([[START[0] + 1e-4 * i, 0.0, START[2], *quat] for i in range(1, 201)])
    t0 = time.monotonic()
    robot.command_trajectory(chunk)
    assert wait_for(lambda: robot.trajectory.pending == 0 and np.isclose(ctrl.calls[-1][1][0], chunk[-1, 0]))
    played = [c for c in list(ctrl.calls) if c[0] >= t0 and c[1][0] > START[0] + 5e-5]
    xs = np.array([c[1][0] for c in played])
    np.testing.assert_allclose(np.unique(xs), chunk[:, 0])  # every point, none skipped
    assert np.all(np.diff(xs) >= 0)  # in order
    duration_s = played[-1][0] - played[0][0]
    assert 0.1 < duration_s < 1.0  # one point per ~1 ms tick, not all at once

    long_a = np.array([[chunk[-1, 0], 0.0001 * i, START[2], *quat] for i in range(1, 3001)])
    chunk_b = np.array([[chunk[-1, 0], -0.0001 * i, START[2], *quat] for i in range(1, 101)])
    robot.command_trajectory(long_a)
    assert wait_for(lambda: ctrl.calls[-1][1][1] > 0.001)
    t_b = time.monotonic()
    robot.command_trajectory(chunk_b, replace=True)
    assert wait_for(lambda: robot.trajectory.pending == 0)
    ys = np.array([c[1][1] for c in list(ctrl.calls) if c[0] >= t_b])
    first_b = int(np.argmax(ys < 0))
    assert ys[first_b] < 0 and np.all(ys[first_b:] < 0.00125)  # after B starts, no point of A again
    assert robot.safety_report()["trajectory"]["replaced_points"] > 2000


def test_proprio_published_at_least_600_hz(make_robot):
    samples: list[float] = []
    robot, _ = make_robot(publish=lambda stream, t, payload: samples.append(t) if stream == "proprio" else None)
    time.sleep(0.05)
    start = len(samples)
    t0 = time.monotonic()
    time.sleep(0.5)
    n, elapsed = len(samples) - start, time.monotonic() - t0
    assert n / elapsed >= 600.0, f"{n / elapsed:.0f} Hz"
    assert np.all(np.diff(samples) >= 0)


def test_teaching_mode_and_back_to_impedance_without_a_jump(make_robot):
    robot, fake = make_robot()
    first = fake.controllers[-1]
    robot.set_mode(RobotMode.TEACHING)
    assert fake.log[-2:] == ["stop_controller", "teaching_mode(True)"] and robot.mode is RobotMode.TEACHING
    calls = len(first.calls)
    moved = (0.55, 0.05, 0.25)  # the operator moves the arm by hand
    with fake._lock:
        fake.o_t_ee = column_major(np.eye(3), moved)
    assert wait_for(lambda: np.allclose(robot.state().ee_pose[:3], moved))
    assert len(first.calls) == calls  # nothing commanded while teaching
    robot.set_mode(RobotMode.IMPEDANCE)
    assert fake.log[-2:] == ["teaching_mode(False)", "start_controller"]
    second = fake.controllers[-1]
    assert second is not first
    np.testing.assert_allclose(second.calls[0][1], moved)
    np.testing.assert_allclose(second.calls[0][2], [0, 0, 0, 1])
    np.testing.assert_allclose(robot.state().target_pose[:3], moved)


def test_reflex_from_set_control_stops_with_reason(make_robot):
    robot, fake = make_robot()
    fake.controllers[-1].fail_with = RuntimeError(REFLEX)
    assert wait_for(lambda: robot.mode is RobotMode.STOPPED)
    report = robot.safety_report()
    assert report["stopped"] and report["stop_reason"].startswith("safety_stop: libfranka: Move command aborted")
    assert "\n" not in report["stop_reason"] and "success_rate" not in report["stop_reason"]
    assert "stop_controller" in fake.log and robot.control_alive
    robot.command_target(robot.state().ee_pose)
    assert robot.safety_report()["held_while_stopped"] >= 1
    robot.reset()
    assert robot.mode is RobotMode.IMPEDANCE and not robot.safety_report()["stopped"]
    assert fake.log[-1] == "start_controller"


def test_controller_ending_with_stored_libfranka_error_stops(make_robot):
    samples = []
    robot, fake = make_robot(publish=lambda stream, t, payload: samples.append(payload))
    fake.reflex('libfranka: Control command aborted: ["communication_constraints_violation"]\nmore')
    assert wait_for(lambda: robot.mode is RobotMode.STOPPED)
    assert "communication_constraints_violation" in robot.safety_report()["stop_reason"]
    assert robot.control_alive and robot.faults == 1
    seen = len(samples)
    assert wait_for(lambda: len(samples) > seen + 10)  # still publishing while stopped
    assert samples[-1].mode is RobotMode.STOPPED
    robot.close()
    assert not robot.control_alive


def test_contact_force_and_estop_latch_a_stop(make_robot):
    robot, fake = make_robot()
    with fake._lock:
        fake.wrench = [0.0, 0.0, 40.0, 0.0, 0.0, 0.0]
    assert wait_for(lambda: robot.mode is RobotMode.STOPPED)
    assert robot.safety_report()["force_stops"] == 1 and "contact force" in robot.safety_report()["stop_reason"]
    with fake._lock:
        fake.wrench = [0.0] * 6
    robot.reset()
    robot.estop("operator e-stop")
    assert robot.mode is RobotMode.STOPPED and robot.safety_report()["stop_reason"] == "operator e-stop"
    assert fake.log[-1] == "stop_controller"


def test_connect_failure_is_one_line(fci_listener, monkeypatch):
    monkeypatch.setattr(panda_connect, "FCI_COMMAND_PORT", fci_listener)
    module = fake_panda_py()
    FakePanda.connect_error = RuntimeError("libfranka: Connection timeout\n  at franka::Network::Network")
    with pytest.raises(DeviceUnavailable) as info:
        PandaRobot(PandaConfig(robot_ip="127.0.0.1"), panda_module=module)
    message = str(info.value)
    assert message.startswith("Franka Panda: cannot connect to 127.0.0.1 (libfranka: Connection timeout)")
    assert "\n" not in message and "franka::Network" not in message and "FCI is activated in Desk" in message


def test_nothing_listening_fails_before_libfranka(monkeypatch):
    monkeypatch.setattr(panda_connect, "FCI_COMMAND_PORT", free_port())
    module = fake_panda_py()
    with pytest.raises(DeviceUnavailable) as info:
        PandaRobot(PandaConfig(robot_ip="127.0.0.1", connect_timeout_s=0.5), panda_module=module)
    assert "cannot connect to 127.0.0.1" in str(info.value) and not FakePanda.instances


def test_package_missing_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "panda_py", None)
    with pytest.raises(DeviceUnavailable) as info:
        PandaRobot(PandaConfig(robot_ip="127.0.0.1"))
    assert "Franka Panda" in str(info.value) and "pip install 'tactilab[panda]'" in str(info.value)
    assert panda_status(PandaConfig()) == (
        False,
        "Franka Panda: Python package 'panda-python' is not installed — pip install 'tactilab[panda]'",
    )


def test_panda_status_with_nothing_listening(monkeypatch):
    stand_in = types.ModuleType("panda_py")
    stand_in.__spec__ = importlib.machinery.ModuleSpec("panda_py", None)
    stand_in.__version__ = "1.1.1"
    monkeypatch.setitem(sys.modules, "panda_py", stand_in)  # the test needs no real panda-python
    monkeypatch.setattr(panda_connect, "FCI_COMMAND_PORT", free_port())
    t0 = time.monotonic()
    ok, line = panda_status(PandaConfig(robot_ip="127.0.0.1"), timeout_s=0.5)
    assert not ok and "\n" not in line and time.monotonic() - t0 < 2.0
    assert line.startswith("Franka Panda: cannot connect to 127.0.0.1") and "refused" in line


def test_config_rejects_what_panda_py_cannot_take():
    with pytest.raises(ValueError):
        PandaConfig(impedance=ImpedanceConfig(nullspace_stiffness=(1.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0)))
    with pytest.raises(ValueError):
        PandaConfig(state_rate_hz=100.0)


def test_real_panda_py_controller_takes_our_arguments():
    """Only where panda-python is installed: its CartesianImpedance builds without a robot, so the
    keyword names, the 6×6 impedance and set_control's 1-D arrays are checked against the real API."""
    controllers = pytest.importorskip("panda_py.controllers")
    ctrl = controllers.CartesianImpedance(**PandaConfig().controller_kwargs())
    pose = np.array([0.5, 0.0, 0.3, 0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)])
    ctrl.set_control(pose[:3], pose[3:], np.zeros(7))
