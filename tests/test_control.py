"""Tests of tactilab.robot.control on the real Panda model (pinocchio)."""

from __future__ import annotations

import importlib.metadata
import math
import threading

import numpy as np
import pinocchio as pin
import pytest

from tactilab.robot.control import (
    CartesianImpedanceController,
    ImpedanceConfig,
    SafetyConfig,
    SafetyGuard,
    TrajectoryBuffer,
    interpolate_chunk,
    slerp,
)

DT = 1e-3
JOINT_DAMPING = 0.5  # N·m·s/rad, added by hand: aba ignores model.damping
ARMATURE = 0.1  # kg·m², reflected rotor inertia
READY_Q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])


class Panda:
    """7-DoF reduced Panda, gravity compensated, with a 1 kHz Euler step."""

    def __init__(self) -> None:
        share = importlib.metadata.distribution("example-robot-data").locate_file("cmeel.prefix/share")
        urdf = share / "example-robot-data/robots/panda_description/urdf/panda.urdf"
        full = pin.buildModelFromUrdf(str(urdf))
        fingers = [full.getJointId(n) for n in ("panda_finger_joint1", "panda_finger_joint2")]
        self.model = pin.buildReducedModel(full, fingers, pin.neutral(full))
        self.model.gravity.linear[:] = 0.0
        self.model.armature[:] = ARMATURE
        self.data = self.model.createData()
        self.tcp = self.model.getFrameId("panda_hand_tcp")
        self.aba_includes_armature = self._check_aba_armature()

    def _check_aba_armature(self) -> bool:
        """Does pin.aba use model.armature? Compare against crba without it."""
        bare = pin.Model(self.model)
        bare.armature[:] = 0.0
        bare_data = bare.createData()
        rng = np.random.default_rng(0)
        q, dq, tau = READY_Q, rng.normal(size=7) * 0.3, rng.normal(size=7)
        mass = pin.crba(bare, bare_data, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        nle = pin.nonLinearEffects(bare, bare_data, q, dq)
        expected = np.linalg.solve(mass + np.diag(self.model.armature), tau - nle)
        return bool(np.allclose(pin.aba(self.model, self.data, q, dq, tau), expected, atol=1e-9))

    def kinematics(self, q):
        pin.framesForwardKinematics(self.model, self.data, q)
        jac = pin.computeFrameJacobian(self.model, self.data, q, self.tcp, pin.LOCAL_WORLD_ALIGNED)
        pose = self.data.oMf[self.tcp]
        return pose.translation.copy(), pose.rotation.copy(), jac

    def mass_matrix(self, q):
        mass = pin.crba(self.model, self.data, q)  # includes armature
        return np.triu(mass) + np.triu(mass, 1).T

    def step(self, q, dq, tau):
        """Semi-implicit Euler: velocity first, then position with the new velocity."""
        tau = tau - JOINT_DAMPING * dq
        if self.aba_includes_armature:
            ddq = pin.aba(self.model, self.data, q, dq, tau)
        else:
            ddq = np.linalg.solve(self.mass_matrix(q), tau - pin.nonLinearEffects(self.model, self.data, q, dq))
        dq = dq + DT * ddq
        return q + DT * dq, dq


@pytest.fixture(scope="module")
def panda() -> Panda:
    return Panda()


def simulate(panda, controller, target_position, target_quaternion, seconds, q=READY_Q):
    """Run the closed loop; returns per-tick TCP positions, rotations and final q."""
    q, dq = q.copy(), np.zeros(7)
    positions, rotations = [], []
    for _ in range(int(round(seconds / DT))):
        p, rot, jac = panda.kinematics(q)
        positions.append(p)
        rotations.append(rot)
        tau = controller.torque(q, dq, jac, p, rot, target_position, target_quaternion)
        q, dq = panda.step(q, dq, tau)
    return np.array(positions), np.array(rotations), q


def quat(rotation) -> np.ndarray:
    return pin.Quaternion(rotation).coeffs().copy()  # pinocchio stores (x, y, z, w)


def test_aba_includes_armature(panda):
    # The simulator integrates with pin.aba; it must see the rotor inertia.
    assert panda.aba_includes_armature


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_position_step_converges_with_expected_overshoot(panda, axis):
    step = np.zeros(3)
    step[axis] = 0.02
    p0, r0, jac = panda.kinematics(READY_Q)
    controller = CartesianImpedanceController(ImpedanceConfig(), READY_Q)
    positions, _, _ = simulate(panda, controller, p0 + step, quat(r0), seconds=2.0)

    error = np.linalg.norm(positions - (p0 + step), axis=1)
    settled_after = np.nonzero(error > 1e-3)[0].max() + 1  # ticks = ms
    assert settled_after <= 1500
    overshoot = float(((positions - p0) @ (step / 0.02)).max() - 0.02) / 0.02

    # D = 2√K is critical for a 1 kg apparent mass only. The Panda's apparent
    # mass along the step (Λ_uu, other TCP axes held stiff) is ~5-12 kg, so
    # ζ ≈ 0.3-0.45 and a second-order step overshoots 20-40 %; the error
    # filter's lag adds a few points and joint damping removes some.
    lam = np.linalg.inv(jac @ np.linalg.solve(panda.mass_matrix(READY_Q), jac.T))
    k = ImpedanceConfig().task_stiffness[axis]
    zeta = 2.0 * math.sqrt(k) / (2.0 * math.sqrt(k * lam[axis, axis]))
    predicted = math.exp(-math.pi * zeta / math.sqrt(1.0 - zeta**2))
    assert overshoot < predicted + 0.06
    assert overshoot < 0.40


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_orientation_step_converges(panda, axis):
    rotvec = np.zeros(3)
    rotvec[axis] = 0.1
    p0, r0, _ = panda.kinematics(READY_Q)
    target_rotation = pin.exp3(rotvec) @ r0  # 0.1 rad about a world axis
    controller = CartesianImpedanceController(ImpedanceConfig(), READY_Q)
    positions, rotations, _ = simulate(panda, controller, p0, quat(target_rotation), seconds=2.0)
    angle = np.array([np.linalg.norm(pin.log3(target_rotation @ r.T)) for r in rotations])
    # Rotational axes are overdamped (ζ ≈ 2-4 with K_rot 50-140 and a wrist
    # inertia of ~0.1-0.6 kg·m²): slow, no overshoot.
    assert angle[-1] < 0.01
    assert angle.max() <= 0.1 + 1e-6
    assert np.linalg.norm(positions - p0, axis=1).max() < 5e-3


def test_nullspace_moves_joints_not_tcp(panda):
    p0, r0, jac = panda.kinematics(READY_Q)
    # Elbow swivel (joints 1 and 3 in opposite senses) is the self-motion here.
    nullspace_q = READY_Q + np.array([0.5, 0.0, -0.5, 0.0, 0.0, 0.0, 0.0])
    controller = CartesianImpedanceController(ImpedanceConfig(), nullspace_q)
    positions, rotations, q_end = simulate(panda, controller, p0, quat(r0), seconds=1.0)

    assert np.linalg.norm(positions - p0, axis=1).max() < 1e-3
    assert max(np.linalg.norm(pin.log3(r0.T @ r)) for r in rotations) < 0.01
    assert np.abs(q_end - READY_Q).max() > 0.01

    dq = np.linspace(-0.2, 0.2, 7)
    tau_null = controller.nullspace_torque(READY_Q, dq, jac)
    assert np.abs(tau_null).max() > 0.1
    np.testing.assert_allclose(jac @ tau_null, 0.0, atol=1e-10)
    # With zero task stiffness (hence zero damping) the torque is the nullspace term.
    no_task = CartesianImpedanceController(ImpedanceConfig(task_stiffness=(0.0,) * 6), nullspace_q)
    tau = no_task.torque(READY_Q, dq, jac, p0, r0, p0 + 0.01, quat(r0))
    np.testing.assert_allclose(tau, tau_null, atol=1e-12)


def test_rotational_error_sign_reduces_error(panda):
    p0, r0, jac = panda.kinematics(READY_Q)
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    target_q = quat(pin.exp3(0.05 * axis) @ r0)
    controller = CartesianImpedanceController(ImpedanceConfig(), READY_Q)
    tau = controller.torque(READY_Q, np.zeros(7), jac, p0, r0, p0, target_q)

    raw = controller.raw_error(p0, r0, p0, target_q)
    np.testing.assert_allclose(raw[3:], math.sin(0.025) * axis, atol=1e-12)  # sin(φ/2)·axis
    # First call after reset: the filter starts from zero error.
    np.testing.assert_allclose(controller.last_error, 0.1 * raw, atol=1e-15)
    # The TCP's angular acceleration from this torque turns it towards the target.
    accel = jac @ np.linalg.solve(panda.mass_matrix(READY_Q), tau)
    assert accel[3:] @ axis > 0.0
    # The other quaternion hemisphere is the same target.
    controller.reset()
    tau_flipped = controller.torque(READY_Q, np.zeros(7), jac, p0, r0, p0, -target_q)
    np.testing.assert_allclose(tau_flipped, tau, atol=1e-12)


def test_external_wrench_feedforward(panda):
    p0, r0, jac = panda.kinematics(READY_Q)
    wrench = np.array([1.0, -2.0, 3.0, 0.1, 0.2, -0.3])
    args = (READY_Q, np.zeros(7), jac, p0, r0, p0 + 0.01, quat(r0))
    on = CartesianImpedanceController(ImpedanceConfig(), READY_Q)
    base = on.torque(*args)
    on.reset()
    np.testing.assert_allclose(on.torque(*args, external_wrench=wrench) - base, jac.T @ wrench)
    off = CartesianImpedanceController(ImpedanceConfig(use_external_wrench_feedforward=False), READY_Q)
    np.testing.assert_allclose(off.torque(*args, external_wrench=wrench), base)


def random_quat(rng):
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def test_slerp_endpoints_norm_and_shortest_path():
    rng = np.random.default_rng(1)
    q0, q1 = random_quat(rng), random_quat(rng)
    if q0 @ q1 < 0:
        q1 = -q1
    assert np.array_equal(slerp(q0, q1, 0.0), q0)
    assert np.array_equal(slerp(q0, q1, 1.0), q1)
    path = slerp(q0, q1, np.linspace(0.0, 1.0, 101))
    np.testing.assert_allclose(np.linalg.norm(path, axis=1), 1.0, atol=1e-12)
    # Constant angular speed: equal angles between consecutive samples.
    steps = np.arccos(np.clip(np.sum(path[1:] * path[:-1], axis=1), -1, 1))
    np.testing.assert_allclose(steps, steps[0], atol=1e-9)
    # Obtuse inputs take the short way: halfway is within the half-angle of both.
    mid = slerp(q0, -q1, 0.5)
    half = math.acos(abs(q0 @ q1)) / 2
    assert math.acos(min(abs(mid @ q0), 1.0)) == pytest.approx(half, abs=1e-9)
    # Antipodal inputs are the same rotation: the path does not rotate.
    for s in (0.0, 0.3, 1.0):
        assert abs(slerp(q0, -q0, s) @ q0) == pytest.approx(1.0, abs=1e-12)
    # Nearly parallel inputs (normalised-lerp branch) stay unit and exact at the ends.
    q2 = q0 + 1e-6 * rng.normal(size=4)
    q2 /= np.linalg.norm(q2)
    near = slerp(q0, q2, np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(np.linalg.norm(near, axis=1), 1.0, atol=1e-12)
    assert np.array_equal(near[-1], q2)


def test_interpolate_chunk_count_last_point_and_spacing():
    rng = np.random.default_rng(2)
    poses = np.zeros((8, 7))
    poses[:, :3] = np.cumsum(rng.normal(scale=0.01, size=(8, 3)), axis=0) + [0.5, 0, 0.3]
    quats = [random_quat(rng)]
    for _ in range(7):
        q = quats[-1] + 0.05 * rng.normal(size=4)
        quats.append(q / np.linalg.norm(q))
    poses[:, 3:] = quats
    start = np.concatenate([[0.45, 0.0, 0.3], quats[0]])

    points = interpolate_chunk(poses, source_rate_hz=10.0, start_pose=start)
    assert points.shape == (800, 7)  # T·1000/10
    assert np.array_equal(points[-1], poses[-1])
    assert np.array_equal(points[99::100], poses)
    assert interpolate_chunk(poses, source_rate_hz=10.0).shape == (700, 7)  # (T-1)·100
    np.testing.assert_allclose(np.linalg.norm(points[:, 3:], axis=1), 1.0, atol=1e-12)
    # Linear in position: equal spacing within a segment, first step from the start.
    seg = points[100:200, :3]
    expected_step = (poses[1, :3] - poses[0, :3]) / 100
    np.testing.assert_allclose(np.diff(seg, axis=0), np.tile(expected_step, (99, 1)), atol=1e-12)
    np.testing.assert_allclose(points[0, :3], start[:3] + (poses[0, :3] - start[:3]) / 100)


def test_trajectory_buffer_fifo_replace_hold_and_drops():
    buf = TrajectoryBuffer(max_points=5)
    assert buf.next_target() is None
    chunk = np.arange(21, dtype=float).reshape(3, 7)
    buf.push_chunk(chunk)
    assert buf.pending == 3
    assert np.array_equal(buf.next_target(), chunk[0])
    buf.push_chunk(chunk + 100)  # latest chunk wins: chunk[1:] discarded
    assert [buf.next_target()[0] for _ in range(3)] == [100.0, 107.0, 114.0]
    held = buf.next_target()  # empty: hold the last published point
    assert np.array_equal(held, chunk[2] + 100)
    assert buf.stats.underruns == 1

    buf.push_chunk(chunk, replace=False)
    buf.push_chunk(chunk + 1, replace=False)  # 6 queued > 5: oldest dropped
    assert buf.pending == 5
    assert buf.stats.dropped_points == 1
    assert buf.next_target()[0] == 7.0
    stats = buf.stats
    assert (stats.pushed_chunks, stats.published_points, stats.replaced_points) == (4, 5, 2)
    with pytest.raises(ValueError):
        buf.next_target()[0] = 1.0  # handed-out points are read-only
    buf.clear()
    assert buf.pending == 0 and buf.next_target() is None


def test_trajectory_buffer_with_producer_thread():
    buf = TrajectoryBuffer(max_points=10_000)
    chunks = 50

    def producer():
        for i in range(chunks):
            points = np.zeros((100, 7))
            points[:, 0] = i * 100 + np.arange(100)
            buf.push_chunk(points, replace=False)

    thread = threading.Thread(target=producer)
    thread.start()
    seen = []
    while thread.is_alive() or buf.pending:
        point = buf.next_target()  # the consumer ticks as fast as it can
        if point is not None:
            seen.append(point[0])
    thread.join()
    published = list(dict.fromkeys(seen))  # drop held repeats (underruns)
    assert published == list(range(chunks * 100))  # FIFO across threads
    assert buf.stats.published_points == chunks * 100
    assert buf.stats.dropped_points == 0


def pose(x, y, z, q=(0.0, 0.0, 0.0, 1.0)):
    return np.array([x, y, z, *q])


def test_safety_guard_clamps_and_counts():
    guard = SafetyGuard(SafetyConfig())
    prev = pose(0.5, 0.0, 0.3)

    small = pose(0.501, 0.0, 0.3)
    np.testing.assert_allclose(guard.filter_target(small, prev), small)
    assert all(v == 0 for v in guard.counters.values())

    outside = guard.filter_target(pose(1.5, 0.0, -0.2), None)
    np.testing.assert_allclose(outside[:3], [0.80, 0.0, 0.05])
    assert guard.counters["workspace_clamps"] == 1

    jump = guard.filter_target(pose(0.6, 0.0, 0.3), prev)
    np.testing.assert_allclose(jump[:3], [0.502, 0.0, 0.3])
    assert guard.counters["step_clamps"] == 1

    turned = np.array([0.0, 0.0, math.sin(0.1), math.cos(0.1)])  # 0.2 rad about z
    rot = guard.filter_target(pose(0.5, 0.0, 0.3, turned), prev)
    assert 2 * math.acos(min(abs(rot[3:] @ prev[3:]), 1.0)) == pytest.approx(0.01, abs=1e-9)
    assert rot[5] > 0  # towards the target
    assert guard.counters["rotation_step_clamps"] == 1

    unnormalised = guard.filter_target(pose(0.5, 0.0, 0.3, (0, 0, 0, 2.0)), prev)
    assert np.linalg.norm(unnormalised[3:]) == pytest.approx(1.0)

    assert guard.check_wrench(np.array([10.0, 10.0, 0.0, 5.0, 5.0, 5.0])) is False
    assert not guard.stopped and guard.stop_reason is None
    assert guard.check_wrench(np.array([20.0, 20.0, 0.0, 0.0, 0.0, 0.0])) is True
    assert guard.stopped and "28.3 N" in guard.stop_reason
    assert guard.counters["force_stops"] == 1
    held = guard.filter_target(pose(0.51, 0.0, 0.3), prev)  # stopped: hold
    np.testing.assert_allclose(held, prev)
    assert guard.counters["held_while_stopped"] == 1

    guard.reset()
    assert not guard.stopped and all(v == 0 for v in guard.counters.values())
