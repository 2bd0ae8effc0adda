"""The viser live view: a real server on loopback following a real SimWorkCell."""

from __future__ import annotations

import socket
import threading
import time
import urllib.request

import numpy as np
import pinocchio as pin
import pytest

from tactilab.backend.views.viser_view import LiveView
from tactilab.robot.sim.cell import MatchPose, SimWorkCell


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_updates(view: LiveView, n: int = 3, timeout_s: float = 3.0) -> None:
    """Block until the update thread has done ``n`` more updates."""
    target = view.stats["updates"] + n
    deadline = time.monotonic() + timeout_s
    while view.stats["updates"] < target:
        assert time.monotonic() < deadline, "update thread stalled"
        time.sleep(0.005)


class Stepper:
    """Steps a cell as fast as it goes in its own thread, like a trial runner does."""

    def __init__(self, cell: SimWorkCell):
        self.cell = cell
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.cell.step()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)


@pytest.fixture(scope="module")
def view():
    v = LiveView(host="127.0.0.1", port=free_port()).start()
    yield v
    v.stop()


@pytest.fixture(scope="module")
def cell():
    return SimWorkCell(pose=MatchPose(14.0, 0.0), seed=0)


def test_serves_http_on_loopback_only(view):
    with urllib.request.urlopen(f"http://127.0.0.1:{view.port}/", timeout=5) as response:
        assert response.status == 200
    assert view.bound_host == "127.0.0.1"
    # 127.0.0.2 is loopback too: a server bound to 0.0.0.0 would answer there.
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.2", view.port), timeout=1).close()


def test_follows_a_stepping_cell_at_30_hz(view, cell):
    view.attach(cell)
    stepper = Stepper(cell)
    try:
        tick0 = cell.tick
        time.sleep(1.3)
        stats = view.stats
    finally:
        stepper.stop()
    assert cell.tick > tick0 + 100, "the cell was not stepped"
    assert stats["rate_hz"] >= 30.0, stats
    assert stats["errors"] == 0, stats
    assert 0.0 < stats["ms_per_update"] < 10.0, stats


def test_mesh_poses_follow_q(view, cell):
    view.attach(cell)
    wait_updates(view)
    before = view.snapshot()["links"]
    target = cell.robot.ee_pose().copy()
    target[:3] += (0.0, 0.05, -0.05)
    cell.robot.command_target(target)
    stepper = Stepper(cell)
    try:
        time.sleep(0.6)
    finally:
        stepper.stop()
    wait_updates(view)
    after = view.snapshot()["links"]
    moved = {name for name in before if not np.allclose(before[name][0], after[name][0], atol=1e-4)}
    assert "/panda/panda_hand_0" in moved and "/panda/panda_link7_0" in moved
    assert "/panda/panda_link0_0" not in moved
    # The drawn hand is the cell's hand at its current q (own FK, same model).
    hand = after["/panda/panda_hand_0"][0]
    model, data = cell.model, cell.model.createData()
    pin.framesForwardKinematics(model, data, cell.q)
    assert np.allclose(hand, data.oMf[model.getFrameId("panda_hand")].translation, atol=1e-6)


def test_follows_a_robot_through_the_robot_interface(view):
    """On hardware the view follows ``Robot.state().q_rad`` (here the simulator's robot, same interface)."""
    cell = SimWorkCell(pose=MatchPose(14.0, 0.0), seed=1)
    target = cell.robot.ee_pose().copy()
    target[:3] += (0.0, -0.04, 0.03)
    cell.robot.command_target(target)
    for _ in range(600):
        cell.step()
    view.follow_robot(cell.robot)
    wait_updates(view)
    hand = view.snapshot()["links"]["/panda/panda_hand_0"][0]
    model, data = cell.model, cell.model.createData()
    pin.framesForwardKinematics(model, data, cell.robot.state().q_rad)
    assert np.allclose(hand, data.oMf[model.getFrameId("panda_hand")].translation, atol=1e-6)
    view.detach()


def test_predicted_and_executed_paths(view, cell):
    view.attach(cell, trace_executed=False)
    s = np.linspace(0.0, 1.0, 10)[:, None]
    chunk = np.array([0.5, 0.0, 0.5]) + s * np.array([0.05, 0.0, 0.02])
    view.set_predicted(chunk)
    view.set_executed(chunk[:4])
    view.append_executed(chunk[4])
    wait_updates(view, 6)
    snap = view.snapshot()
    assert snap["predicted_segments"] == 9
    assert snap["executed_segments"] == 4
    view.clear_paths()
    wait_updates(view, 6)
    snap = view.snapshot()
    assert snap["predicted_segments"] == 0 and snap["executed_segments"] == 0
    with pytest.raises(ValueError):
        view.set_predicted(np.zeros((4, 2)))


def test_match_flame_force_and_breakage(view):
    # The test owns this cell and forces its match states directly; the view only reads them.
    cell = SimWorkCell(pose=MatchPose(14.0, 0.0), seed=0)
    view.attach(cell)
    wait_updates(view)
    snap = view.snapshot()
    assert not snap["flame_visible"] and snap["force_arrow"] is None and snap["head_visible"]
    whole_m = snap["match_length_m"]
    assert whole_m == pytest.approx(cell.config.grasp.match_length_m, abs=1e-3)

    cell._contact_wrench[:3] = (0.0, 0.0, 2.0)
    cell.match.lit, cell.match.events.ignition_t_s = True, cell.time_s()
    wait_updates(view)
    snap = view.snapshot()
    assert snap["flame_visible"]
    tip, head = snap["force_arrow"]
    assert np.allclose(tip, cell.tip_position, atol=1e-6)
    assert head[2] - tip[2] > 0.01  # 2 N upwards

    cell.match.lit, cell.match.broken = False, True
    cell._contact_wrench[:3] = 0.0
    wait_updates(view)
    snap = view.snapshot()
    assert not snap["flame_visible"] and snap["force_arrow"] is None
    assert not snap["head_visible"] and snap["match_length_m"] < 0.6 * whole_m


def test_replays_a_joint_trajectory(view, cell):
    view.detach()
    wait_updates(view)
    home = view.snapshot()["links"]["/panda/panda_hand_0"][0]
    q0 = np.array(cell.q)
    t = np.linspace(0.0, 0.4, 41)
    q = q0 + np.outer(t / 0.4, [0.3, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0])
    view.play_joint_trajectory(t, q)
    assert view.playing
    time.sleep(0.2)
    mid = view.snapshot()
    time.sleep(0.4)
    wait_updates(view)
    end = view.snapshot()
    assert not view.playing
    assert mid["executed_segments"] == 40
    hand = [s["links"]["/panda/panda_hand_0"][0] for s in (mid, end)]
    assert not np.allclose(hand[0], home, atol=1e-3) and not np.allclose(hand[0], hand[1], atol=1e-3)
    with pytest.raises(ValueError):
        view.play_joint_trajectory(t, q[:, :3])
    view.stop_playback()


def test_update_errors_are_counted_not_fatal(view):
    bad = SimWorkCell(pose=MatchPose(14.0, 0.0), seed=0)
    bad.q = np.zeros(3)  # wrong size: forward kinematics raises in the update thread
    errors0 = view.stats["errors"]
    view.attach(bad)
    wait_updates(view, 3)
    view.detach()
    wait_updates(view, 3)
    stats = view.stats
    assert stats["errors"] > errors0 and stats["running"] and stats["last_error"]


def test_taken_port_is_reported_honestly():
    with socket.socket() as blocker:
        blocker.bind(("127.0.0.1", 0))
        blocker.listen()
        taken = blocker.getsockname()[1]
        view = LiveView(host="127.0.0.1", port=taken).start()
        try:
            assert view.requested_port == taken and view.port != taken
            with urllib.request.urlopen(view.url, timeout=5) as response:
                assert response.status == 200
        finally:
            view.stop()


def test_stop_frees_threads_and_port():
    before = set(threading.enumerate())
    port = free_port()
    view = LiveView(host="127.0.0.1", port=port).start()
    wait_updates(view)
    assert len(set(threading.enumerate()) - before) >= 2  # update thread + viser's event loop
    view.stop()
    view.stop()  # idempotent
    deadline = time.monotonic() + 5.0
    while set(threading.enumerate()) - before and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not (set(threading.enumerate()) - before)
    assert not view.stats["running"]
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
